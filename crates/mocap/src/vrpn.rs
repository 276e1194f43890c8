//! Sans-IO VRPN codec for the TCP-only tracker client.
//!
//! The session, as this client runs it (vrpn/vrpn: vrpn_Connection.C; notes in
//! `shared/docs/mocap-protocols.md` §1):
//!
//! 1. TCP connect to the server (port 3883); both sides write a 24-byte cookie
//!    (`vrpn: ver. 07.38`, two spaces, the remote-log digit, NULs). [`check_cookie`] accepts
//!    any `07.xx` minor version, like the library (it compares only up to the last `.`).
//! 2. No UDP description is sent, so the server sends everything over TCP.
//! 3. The server describes its senders (type -1) and message types (type -2), mapping its own
//!    numeric ids to names. [`Session`] keeps both maps.
//! 4. Tracker reports follow. Only `vrpn_Tracker Pos_Quat` (exactly 64 bytes: `i32` sensor,
//!    `i32` padding, `f64` x, y, z, `f64` quaternion x, y, z, w) is turned into poses.
//!
//! Message framing (all big-endian): `u32` length = 24 + unpadded payload length, `u32`
//! seconds, `u32` microseconds (the sender's wall clock), `i32` sender id, `i32` type id,
//! `u32` sequence number, then the payload padded with zeros to a multiple of 8.

use std::collections::HashMap;

use crate::error::DecodeError;
use crate::wire::{Endian, Reader, fixed_str};

/// Default TCP port of a VRPN server.
pub const DEFAULT_PORT: u16 = 3883;
/// Bytes of the cookie.
pub const COOKIE_LEN: usize = 24;
/// Bytes of a message header (with the sequence-number word).
pub const HEADER_LEN: usize = 24;
/// The magic this client sends (vrpn/vrpn: vrpn_Connection.C `vrpn_MAGIC`).
pub const MAGIC: &[u8; 16] = b"vrpn: ver. 07.38";
/// The part of the magic that must match (up to the last `.`).
pub const MAGIC_MAJOR: &[u8] = b"vrpn: ver. 07";
/// Largest message accepted; anything bigger is garbage or hostile (the library's TCP buffer
/// is far smaller for tracker traffic).
pub const MAX_MESSAGE_LEN: usize = 1 << 20;

/// Most sender (or type) descriptions one session keeps: 4096. A VRPN server numbers its
/// senders and types from 0, one per device and message type it serves (tens, not thousands);
/// a stream describing more (corrupt or hostile, a new id in every message) is an error that
/// ends the session, so the maps cannot grow without bound.
pub const MAX_DESCRIPTIONS: usize = 4096;
/// Type name of position + orientation reports.
pub const POS_QUAT: &str = "vrpn_Tracker Pos_Quat";
/// System message type: sender description.
pub const SENDER_DESCRIPTION: i32 = -1;
/// System message type: type description.
pub const TYPE_DESCRIPTION: i32 = -2;
/// System message type: UDP description.
pub const UDP_DESCRIPTION: i32 = -3;
/// System message type: log description.
pub const LOG_DESCRIPTION: i32 = -4;

/// The cookie this client sends: remote logging off.
pub fn client_cookie() -> [u8; COOKIE_LEN] {
    let mut c = [0u8; COOKIE_LEN];
    c[..16].copy_from_slice(MAGIC);
    c[16] = b' ';
    c[17] = b' ';
    c[18] = b'0';
    c
}

/// What a peer's cookie said.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cookie {
    /// version text after `vrpn: ver. `, e.g. `07.38`
    pub version: String,
    /// remote-log mode digit (0 none, 1 incoming, 2 outgoing, 3 both)
    pub log_mode: u8,
}

/// Check a peer's 24-byte cookie: wrong magic is [`DecodeError::Invalid`] at offset 0, another
/// major version [`DecodeError::UnsupportedVersion`] at offset 11.
pub fn check_cookie(b: &[u8]) -> Result<Cookie, DecodeError> {
    let mut r = Reader::new(b, Endian::Big, "VRPN cookie");
    let magic = r.bytes(16)?;
    if !magic.starts_with(b"vrpn: ver. ") {
        return Err(r.invalid(0, format!("not a VRPN cookie: {:?}", fixed_str(magic))));
    }
    let version = fixed_str(magic.get(11..).unwrap_or(&[]));
    if !magic.starts_with(MAGIC_MAJOR) {
        return Err(DecodeError::UnsupportedVersion {
            what: "VRPN",
            version,
            offset: 11,
        });
    }
    r.skip(2)?;
    let at = r.offset();
    let d = r.u8()?;
    if !(b'0'..=b'3').contains(&d) {
        return Err(r.invalid(at, format!("remote-log digit {d:#04x}, must be '0'..'3'")));
    }
    r.skip(COOKIE_LEN - 19)?;
    Ok(Cookie {
        version,
        log_mode: d - b'0',
    })
}

/// A message header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// 24 + unpadded payload length
    pub len: u32,
    /// sender's time stamp, seconds (Unix epoch, the sender's wall clock)
    pub secs: u32,
    /// sender's time stamp, microseconds
    pub usecs: u32,
    /// sender id, in the sender's numbering
    pub sender: i32,
    /// type id, in the sender's numbering; negative = system message
    pub type_id: i32,
    /// sequence number (ignored by receivers)
    pub sequence: u32,
}

impl Header {
    /// The time stamp in seconds.
    pub fn time_s(&self) -> f64 {
        f64::from(self.secs) + f64::from(self.usecs) * 1e-6
    }
}

/// One message cut from the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Framed<'a> {
    /// its header
    pub header: Header,
    /// its payload, without the padding
    pub payload: &'a [u8],
    /// bytes it took in the stream, padding included
    pub consumed: usize,
}

/// Decode one framed message at the start of `buf`.
///
/// `Ok(None)` means more bytes are needed.
pub fn decode_message(buf: &[u8]) -> Result<Option<Framed<'_>>, DecodeError> {
    if buf.len() < HEADER_LEN {
        return Ok(None);
    }
    let mut r = Reader::new(buf, Endian::Big, "VRPN message header");
    let h = Header {
        len: r.u32()?,
        secs: r.u32()?,
        usecs: r.u32()?,
        sender: r.i32()?,
        type_id: r.i32()?,
        sequence: r.u32()?,
    };
    let len = h.len as usize;
    if len < HEADER_LEN {
        return Err(r.invalid(0, format!("length {len} shorter than the 24-byte header")));
    }
    if len > MAX_MESSAGE_LEN {
        return Err(r.invalid(
            0,
            format!("length {len} above the {MAX_MESSAGE_LEN}-byte limit"),
        ));
    }
    let payload_len = len - HEADER_LEN;
    let padded = HEADER_LEN + payload_len.div_ceil(8) * 8;
    match (buf.get(HEADER_LEN..len), buf.len() >= padded) {
        (Some(payload), true) => Ok(Some(Framed {
            header: h,
            payload,
            consumed: padded,
        })),
        _ => Ok(None),
    }
}

/// A `vrpn_Tracker Pos_Quat` report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosQuat {
    /// sensor index within the tracker
    pub sensor: i32,
    /// position x, y, z, in the server's units and frame (Vicon, Motive: metres)
    pub position: [f64; 3],
    /// orientation quaternion x, y, z, w (vrpn quat.h order)
    pub quat: [f64; 4],
}

/// Decode a Pos_Quat payload; it must be exactly 64 bytes, as the library requires.
pub fn decode_pos_quat(payload: &[u8]) -> Result<PosQuat, DecodeError> {
    let mut r = Reader::new(payload, Endian::Big, "vrpn_Tracker Pos_Quat");
    if payload.len() != 64 {
        return Err(r.invalid(0, format!("payload of {} bytes, must be 64", payload.len())));
    }
    let sensor = r.i32()?;
    r.skip(4)?;
    let position = [r.f64()?, r.f64()?, r.f64()?];
    let quat = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
    Ok(PosQuat {
        sensor,
        position,
        quat,
    })
}

/// Decode a sender or type description payload: `u32` length (strlen + 1), name, NUL.
pub fn decode_description(payload: &[u8]) -> Result<String, DecodeError> {
    let mut r = Reader::new(payload, Endian::Big, "VRPN description");
    let n = r.u32()? as usize;
    if n == 0 {
        return Err(r.invalid(0, "name length 0 (must count the NUL)"));
    }
    let at = r.offset();
    let b = r.bytes(n)?;
    match b.split_last() {
        Some((0, name)) => Ok(String::from_utf8_lossy(name).into_owned()),
        _ => Err(r.invalid(at + n - 1, "name not NUL-terminated")),
    }
}

/// What the session made of a message.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// the server named one of its senders
    Sender {
        /// the server's id
        id: i32,
        /// the name (tracker name)
        name: String,
    },
    /// the server named one of its message types
    Type {
        /// the server's id
        id: i32,
        /// the type name
        name: String,
    },
    /// a tracker pose report
    Tracker {
        /// the tracker (sender) name
        tracker: String,
        /// the report
        report: PosQuat,
        /// the report's time stamp (message header), seconds, server wall clock
        time_s: f64,
    },
    /// anything else (velocity, acceleration, pong, ...): its sender and type, by name when
    /// described
    Other {
        /// sender name or `#<id>`
        sender: String,
        /// type name or `#<id>`
        type_name: String,
        /// unpadded payload length
        len: usize,
    },
}

/// The receiving half of a TCP-only session: feed bytes as they arrive, pull events.
#[derive(Debug, Default)]
pub struct Session {
    buf: Vec<u8>,
    pos: usize,
    consumed: usize,
    cookie: Option<Cookie>,
    senders: HashMap<i32, String>,
    types: HashMap<i32, String>,
}

impl Session {
    /// A session waiting for the peer's cookie.
    pub fn new() -> Session {
        Session::default()
    }

    /// Append received bytes.
    pub fn feed(&mut self, bytes: &[u8]) {
        if self.pos > 0 && self.pos == self.buf.len() {
            self.buf.clear();
            self.pos = 0;
        } else if self.pos > 64 * 1024 {
            self.buf.drain(..self.pos);
            self.pos = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The peer's cookie, once read.
    pub fn cookie(&self) -> Option<&Cookie> {
        self.cookie.as_ref()
    }

    /// Name of the server's sender `id`, if described.
    pub fn sender_name(&self, id: i32) -> Option<&str> {
        self.senders.get(&id).map(String::as_str)
    }

    /// Name of the server's type `id`, if described.
    pub fn type_name(&self, id: i32) -> Option<&str> {
        self.types.get(&id).map(String::as_str)
    }

    /// Bytes of the stream consumed so far (for error offsets).
    pub fn stream_offset(&self) -> usize {
        self.consumed
    }

    /// The next event, `Ok(None)` when more bytes are needed. Errors carry the offset in the
    /// whole stream (cookie included); after an error the session is unusable (reconnect).
    pub fn poll(&mut self) -> Result<Option<Event>, DecodeError> {
        let rest = self.buf.get(self.pos..).unwrap_or(&[]);
        if self.cookie.is_none() {
            if rest.len() < COOKIE_LEN {
                return Ok(None);
            }
            let c = check_cookie(rest.get(..COOKIE_LEN).unwrap_or(&[]))
                .map_err(|e| e.shifted(self.consumed))?;
            self.cookie = Some(c);
            self.advance(COOKIE_LEN);
            return self.poll();
        }
        let base = self.consumed;
        let Some(Framed {
            header: h,
            payload,
            consumed: used,
        }) = decode_message(rest).map_err(|e| e.shifted(base))?
        else {
            return Ok(None);
        };
        let event = match h.type_id {
            SENDER_DESCRIPTION | TYPE_DESCRIPTION => {
                let name = decode_description(payload).map_err(|e| e.shifted(base + HEADER_LEN))?;
                let (map, what) = if h.type_id == SENDER_DESCRIPTION {
                    (&self.senders, "sender")
                } else {
                    (&self.types, "type")
                };
                if map.len() >= MAX_DESCRIPTIONS && !map.contains_key(&h.sender) {
                    return Err(DecodeError::Invalid {
                        what: "VRPN description",
                        offset: base,
                        reason: format!(
                            "more than {MAX_DESCRIPTIONS} {what} descriptions (id {})",
                            h.sender
                        ),
                    });
                }
                if h.type_id == SENDER_DESCRIPTION {
                    self.senders.insert(h.sender, name.clone());
                    Event::Sender { id: h.sender, name }
                } else {
                    self.types.insert(h.sender, name.clone());
                    Event::Type { id: h.sender, name }
                }
            }
            t => {
                let type_name = self.types.get(&t).cloned();
                let sender = self
                    .senders
                    .get(&h.sender)
                    .cloned()
                    .unwrap_or_else(|| format!("#{}", h.sender));
                if type_name.as_deref() == Some(POS_QUAT) {
                    let report =
                        decode_pos_quat(payload).map_err(|e| e.shifted(base + HEADER_LEN))?;
                    Event::Tracker {
                        tracker: sender,
                        report,
                        time_s: h.time_s(),
                    }
                } else {
                    Event::Other {
                        sender,
                        type_name: type_name.unwrap_or_else(|| format!("#{t}")),
                        len: payload.len(),
                    }
                }
            }
        };
        self.advance(used);
        Ok(Some(event))
    }

    fn advance(&mut self, n: usize) {
        self.pos += n;
        self.consumed += n;
    }
}

/// The cookie a server sends. vrpn_server 07.38 sends the same 24 bytes as its clients
/// (magic, two spaces, log digit `0`, NULs; checked against the recorded session in
/// `shared/fixtures/vrpn/vrpn-07.38-loopback/s2c.bin`).
pub fn server_cookie() -> [u8; COOKIE_LEN] {
    client_cookie()
}

/// A payload too long for one VRPN message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("VRPN payload of {len} bytes is above the {MAX_MESSAGE_LEN}-byte message limit")]
pub struct MessageTooLong {
    /// payload length, bytes
    pub len: usize,
}

/// Append one framed message to `out`: the 24-byte header (its `len` computed from the
/// payload, the `len` field of `header` is ignored), the payload, then zeros up to a multiple
/// of 8 (vrpn/vrpn: vrpn_Connection.C `marshall_message`).
pub fn encode_message(
    out: &mut Vec<u8>,
    header: &Header,
    payload: &[u8],
) -> Result<(), MessageTooLong> {
    let too_long = MessageTooLong { len: payload.len() };
    if payload.len() > MAX_MESSAGE_LEN - HEADER_LEN {
        return Err(too_long);
    }
    let len = u32::try_from(HEADER_LEN + payload.len()).map_err(|_| too_long)?;
    out.extend_from_slice(&len.to_be_bytes());
    out.extend_from_slice(&header.secs.to_be_bytes());
    out.extend_from_slice(&header.usecs.to_be_bytes());
    out.extend_from_slice(&header.sender.to_be_bytes());
    out.extend_from_slice(&header.type_id.to_be_bytes());
    out.extend_from_slice(&header.sequence.to_be_bytes());
    out.extend_from_slice(payload);
    out.resize(
        out.len() + payload.len().next_multiple_of(8) - payload.len(),
        0,
    );
    Ok(())
}

/// The payload of a sender or type description: `u32` strlen + 1, the name, a NUL.
pub fn encode_description(name: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(name.len() + 5);
    // Names come from configs; one longer than 4 GiB cannot reach this point.
    let n = u32::try_from(name.len() + 1).unwrap_or(u32::MAX);
    out.extend_from_slice(&n.to_be_bytes());
    out.extend_from_slice(name.as_bytes());
    out.push(0);
    out
}

/// The 64-byte payload of a `vrpn_Tracker Pos_Quat` report. The word after the sensor is the
/// sensor number again, as the library writes it (vrpn/vrpn: vrpn_Tracker.C `encode_to`).
pub fn encode_pos_quat(r: &PosQuat) -> [u8; 64] {
    let mut out = [0u8; 64];
    let words = [r.sensor.to_be_bytes(), r.sensor.to_be_bytes()];
    let doubles = [
        r.position[0],
        r.position[1],
        r.position[2],
        r.quat[0],
        r.quat[1],
        r.quat[2],
        r.quat[3],
    ];
    for (chunk, w) in out.chunks_exact_mut(4).zip(words) {
        chunk.copy_from_slice(&w);
    }
    for (chunk, d) in out
        .get_mut(8..)
        .unwrap_or(&mut [])
        .chunks_exact_mut(8)
        .zip(doubles)
    {
        chunk.copy_from_slice(&d.to_be_bytes());
    }
    out
}

/// The sending half of a server's session: numbers the messages of one connection (the
/// header's sequence word counts every message the connection carried, descriptions
/// included, as vrpn_server does) and frames descriptions and reports.
#[derive(Debug, Clone, Default)]
pub struct Encoder {
    sequence: u32,
}

impl Encoder {
    /// A connection's first message will carry sequence number 0.
    pub fn new() -> Encoder {
        Encoder::default()
    }

    fn push(
        &mut self,
        out: &mut Vec<u8>,
        sender: i32,
        type_id: i32,
        secs: u32,
        usecs: u32,
        payload: &[u8],
    ) -> Result<(), MessageTooLong> {
        let h = Header {
            len: 0,
            secs,
            usecs,
            sender,
            type_id,
            sequence: self.sequence,
        };
        encode_message(out, &h, payload)?;
        self.sequence = self.sequence.wrapping_add(1);
        Ok(())
    }

    /// Describe sender `id` as `name` (time stamp `secs`.`usecs`, Unix epoch).
    pub fn sender_description(
        &mut self,
        out: &mut Vec<u8>,
        id: i32,
        name: &str,
        secs: u32,
        usecs: u32,
    ) -> Result<(), MessageTooLong> {
        self.push(
            out,
            id,
            SENDER_DESCRIPTION,
            secs,
            usecs,
            &encode_description(name),
        )
    }

    /// Describe message type `id` as `name`.
    pub fn type_description(
        &mut self,
        out: &mut Vec<u8>,
        id: i32,
        name: &str,
        secs: u32,
        usecs: u32,
    ) -> Result<(), MessageTooLong> {
        self.push(
            out,
            id,
            TYPE_DESCRIPTION,
            secs,
            usecs,
            &encode_description(name),
        )
    }

    /// A Pos_Quat report from `sender`, whose type this connection described as `type_id`.
    pub fn pos_quat(
        &mut self,
        out: &mut Vec<u8>,
        sender: i32,
        type_id: i32,
        report: &PosQuat,
        secs: u32,
        usecs: u32,
    ) -> Result<(), MessageTooLong> {
        self.push(out, sender, type_id, secs, usecs, &encode_pos_quat(report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::Writer;

    fn message(sender: i32, type_id: i32, payload: &[u8]) -> Vec<u8> {
        let mut w = Writer::new(Endian::Big);
        w.u32(24 + payload.len() as u32)
            .u32(1)
            .u32(500_000)
            .i32(sender)
            .i32(type_id)
            .u32(0)
            .bytes(payload);
        while w.len() % 8 != 0 {
            w.u8(0);
        }
        w.into_vec()
    }

    fn description(name: &str) -> Vec<u8> {
        let mut w = Writer::new(Endian::Big);
        w.u32(name.len() as u32 + 1).bytes(name.as_bytes()).u8(0);
        w.into_vec()
    }

    #[test]
    fn cookie_round_trip_and_minor_versions() {
        let c = client_cookie();
        assert_eq!(&c[..19], b"vrpn: ver. 07.38  0");
        assert_eq!(
            check_cookie(&c).unwrap(),
            Cookie {
                version: "07.38".into(),
                log_mode: 0
            }
        );
        let mut older = c;
        older[14..16].copy_from_slice(b"35");
        assert_eq!(check_cookie(&older).unwrap().version, "07.35");
    }

    #[test]
    fn wrong_cookie_and_major_version_are_named() {
        let mut bad = client_cookie();
        bad[0] = b'X';
        let e = check_cookie(&bad).unwrap_err();
        assert!(matches!(e, DecodeError::Invalid { offset: 0, .. }), "{e}");
        let mut v6 = client_cookie();
        v6[12] = b'6';
        let e = check_cookie(&v6).unwrap_err();
        assert!(e.to_string().contains("06.38"), "{e}");
        assert_eq!(e.offset(), 11);
    }

    #[test]
    fn a_stream_describing_endless_senders_is_an_error_not_growth() {
        let mut s = Session::new();
        s.feed(&client_cookie());
        for id in 0..MAX_DESCRIPTIONS as i32 {
            s.feed(&message(id, SENDER_DESCRIPTION, &description("t")));
            assert!(matches!(s.poll(), Ok(Some(Event::Sender { .. }))), "{id}");
        }
        // Renaming a known sender is fine; one more new id is not.
        s.feed(&message(7, SENDER_DESCRIPTION, &description("renamed")));
        assert!(s.poll().is_ok());
        assert_eq!(s.sender_name(7), Some("renamed"));
        s.feed(&message(
            -5,
            SENDER_DESCRIPTION,
            &description("one too many"),
        ));
        let e = s.poll().unwrap_err();
        assert!(
            e.to_string()
                .contains("more than 4096 sender descriptions (id -5)"),
            "{e}"
        );
        assert_eq!(s.sender_name(-5), None);
    }

    #[test]
    fn session_maps_ids_and_decodes_pos_quat() {
        let mut s = Session::new();
        let mut stream = client_cookie().to_vec();
        stream.extend(message(5, SENDER_DESCRIPTION, &description("cf1")));
        stream.extend(message(9, TYPE_DESCRIPTION, &description(POS_QUAT)));
        let mut pq = Writer::new(Endian::Big);
        pq.i32(1)
            .i32(1)
            .f64(0.5)
            .f64(-1.0)
            .f64(2.0)
            .f64(0.0)
            .f64(0.0)
            .f64(0.0)
            .f64(1.0);
        stream.extend(message(5, 9, &pq.into_vec()));
        // Fed one byte at a time, the session must give the same events.
        for b in &stream {
            s.feed(std::slice::from_ref(b));
        }
        assert_eq!(
            s.poll().unwrap(),
            Some(Event::Sender {
                id: 5,
                name: "cf1".into()
            })
        );
        assert_eq!(
            s.poll().unwrap(),
            Some(Event::Type {
                id: 9,
                name: POS_QUAT.into()
            })
        );
        let Some(Event::Tracker {
            tracker,
            report,
            time_s,
        }) = s.poll().unwrap()
        else {
            panic!("no report")
        };
        assert_eq!(tracker, "cf1");
        assert_eq!(
            report,
            PosQuat {
                sensor: 1,
                position: [0.5, -1.0, 2.0],
                quat: [0.0, 0.0, 0.0, 1.0]
            }
        );
        assert!((time_s - 1.5).abs() < 1e-9);
        assert_eq!(s.poll().unwrap(), None);
    }

    #[test]
    fn pos_quat_of_wrong_length_is_rejected_at_the_payload_offset() {
        let mut s = Session::new();
        s.feed(&client_cookie());
        s.feed(&message(0, TYPE_DESCRIPTION, &description(POS_QUAT)));
        s.feed(&message(0, 0, &[0; 56]));
        s.poll().unwrap();
        let e = s.poll().unwrap_err();
        let msg_start = COOKIE_LEN + 24 + 32;
        assert_eq!(e.offset(), msg_start + HEADER_LEN, "{e}");
    }

    #[test]
    fn header_length_rules() {
        let mut m = message(0, 0, &[]);
        m[3] = 10; // length 10 < 24
        assert!(decode_message(&m).is_err());
        let mut big = message(0, 0, &[]);
        big[0] = 0x7f;
        assert!(
            decode_message(&big)
                .unwrap_err()
                .to_string()
                .contains("limit")
        );
        let partial = message(0, 0, &[1, 2, 3]);
        assert_eq!(
            decode_message(&partial[..30]).unwrap(),
            None,
            "padding not yet received"
        );
        assert_eq!(
            decode_message(&partial)
                .unwrap()
                .map(|m| (m.payload.len(), m.consumed)),
            Some((3, 32))
        );
    }

    #[test]
    fn encoder_output_is_what_the_session_decodes() {
        let mut e = Encoder::new();
        let mut stream = server_cookie().to_vec();
        e.sender_description(&mut stream, 3, "cf7", 10, 20).unwrap();
        e.type_description(&mut stream, 0, POS_QUAT, 10, 20)
            .unwrap();
        let r = PosQuat {
            sensor: 2,
            position: [1.25, -0.5, 0.75],
            quat: [0.0, 0.0, 0.6, 0.8],
        };
        e.pos_quat(&mut stream, 3, 0, &r, 11, 250_000).unwrap();
        assert_eq!(stream.len() % 8, 0);
        let mut s = Session::new();
        s.feed(&stream);
        assert_eq!(
            s.poll().unwrap(),
            Some(Event::Sender {
                id: 3,
                name: "cf7".into()
            })
        );
        s.poll().unwrap();
        let Some(Event::Tracker {
            tracker,
            report,
            time_s,
        }) = s.poll().unwrap()
        else {
            panic!("no report")
        };
        assert_eq!((tracker.as_str(), report), ("cf7", r));
        assert!((time_s - 11.25).abs() < 1e-9);
        // Sequence numbers count every message of the connection.
        let third = decode_message(&stream[COOKIE_LEN + 32 + 56..])
            .unwrap()
            .unwrap();
        assert_eq!(third.header.sequence, 2);
        assert_eq!(
            &third.payload[4..8],
            &2i32.to_be_bytes(),
            "sensor written twice"
        );
    }

    #[test]
    fn oversized_payloads_are_refused_not_truncated() {
        let mut out = Vec::new();
        let h = Header {
            len: 0,
            secs: 0,
            usecs: 0,
            sender: 0,
            type_id: 0,
            sequence: 0,
        };
        let big = vec![0u8; MAX_MESSAGE_LEN];
        assert_eq!(
            encode_message(&mut out, &h, &big),
            Err(MessageTooLong { len: big.len() })
        );
        assert!(out.is_empty());
    }

    proptest::proptest! {
        #[test]
        fn any_report_round_trips(
            sensor in proptest::prelude::any::<i32>(),
            v in proptest::collection::vec(-1e6f64..1e6, 7),
            secs in proptest::prelude::any::<u32>(),
            usecs in 0u32..1_000_000,
        ) {
            let r = PosQuat { sensor, position: [v[0], v[1], v[2]], quat: [v[3], v[4], v[5], v[6]] };
            proptest::prop_assert_eq!(decode_pos_quat(&encode_pos_quat(&r)).unwrap(), r);
            let mut out = Vec::new();
            Encoder::new().pos_quat(&mut out, 1, 2, &r, secs, usecs).unwrap();
            let m = decode_message(&out).unwrap().unwrap();
            proptest::prop_assert_eq!(m.consumed, out.len());
            proptest::prop_assert_eq!((m.header.secs, m.header.usecs, m.header.sender, m.header.type_id), (secs, usecs, 1, 2));
        }
    }
}
