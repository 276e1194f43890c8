//! Port 15: link services — echo (channel 0), source (1), sink (2) and the null packet (3),
//! plus the empty-ack byte the radio chip answers with when it has nothing queued.
//!
//! Source: crazyflie-firmware: src/modules/src/crtpservice.c (echo, source, sink handlers),
//! src/modules/interface/crtp.h (`CRTP_IS_NULL_PACKET`); crazyflie2-nrf-firmware: src/esb.c
//! (empty ack `F3 | down << 2`); cflib: crazyflie/platformservice.py (source probe at connect).

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::packet::{MAX_DATA, Packet, PacketError, port};
use crate::setpoint::checked_packet;
use crate::wire::Reader;

/// The text a Crazyflie puts in its link-source reply.
pub const SOURCE_TEXT: &str = "Bitcraze Crazyflie";

/// Bounded payload shared by echo and sink (at most [`MAX_DATA`] bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Payload {
    buf: [u8; MAX_DATA],
    len: u8,
}

impl Payload {
    fn new(data: &[u8]) -> Result<Payload, PacketError> {
        if data.len() > MAX_DATA {
            return Err(PacketError::TooLong { len: data.len() });
        }
        let mut buf = [0u8; MAX_DATA];
        buf[..data.len()].copy_from_slice(data);
        Ok(Payload {
            buf,
            len: data.len() as u8,
        })
    }

    fn data(&self) -> &[u8] {
        &self.buf[..self.len as usize]
    }
}

/// Channel 0: echo. The Crazyflie returns the packet unchanged (after `crtpsrv.echoDelay` ms).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct LinkEcho(Payload);

impl LinkEcho {
    /// An echo packet carrying `data` (at most 30 bytes).
    pub fn new(data: &[u8]) -> Result<LinkEcho, PacketError> {
        Payload::new(data).map(LinkEcho)
    }

    /// The bytes carried.
    pub fn data(&self) -> &[u8] {
        self.0.data()
    }
}

impl Command for LinkEcho {
    const PORT: u8 = port::LINK;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        checked_packet(Self::PORT, Self::CHANNEL, self.data())
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "link echo")?;
        // A Packet never holds more than 30 bytes, so this cannot fail.
        Payload::new(packet.data())
            .map(LinkEcho)
            .map_err(|_| DecodeError::Length {
                what: "link echo",
                expected: MAX_DATA,
                got: packet.data_len(),
            })
    }
}

impl Describe for LinkEcho {
    fn kind(&self) -> &'static str {
        "link_echo"
    }

    fn fields(&self) -> Vec<Field> {
        vec![Field::new("data", Value::Bytes(self.data().to_vec()))]
    }
}

/// Channel 2: sink. The Crazyflie discards it (used for uplink throughput tests).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct LinkSink(Payload);

impl LinkSink {
    /// A sink packet carrying `data` (at most 30 bytes).
    pub fn new(data: &[u8]) -> Result<LinkSink, PacketError> {
        Payload::new(data).map(LinkSink)
    }

    /// The bytes carried.
    pub fn data(&self) -> &[u8] {
        self.0.data()
    }
}

impl Command for LinkSink {
    const PORT: u8 = port::LINK;
    const CHANNEL: u8 = 2;

    fn encode(&self) -> Packet {
        checked_packet(Self::PORT, Self::CHANNEL, self.data())
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "link sink")?;
        Payload::new(packet.data())
            .map(LinkSink)
            .map_err(|_| DecodeError::Length {
                what: "link sink",
                expected: MAX_DATA,
                got: packet.data_len(),
            })
    }
}

impl Describe for LinkSink {
    fn kind(&self) -> &'static str {
        "link_sink"
    }

    fn fields(&self) -> Vec<Field> {
        vec![Field::new("data", Value::Bytes(self.data().to_vec()))]
    }
}

/// Channel 1 request `00`: the link-source probe cflib sends at connect (§9.2 #30). The
/// firmware answers any channel-1 packet; this type decodes only cflib's form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SourceRequest;

impl Command for SourceRequest {
    const PORT: u8 = port::LINK;
    const CHANNEL: u8 = 1;

    fn encode(&self) -> Packet {
        checked_packet(Self::PORT, Self::CHANNEL, &[0])
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "link source request")?;
        let mut r = Reader::new(packet.data(), "link source request");
        match r.u8()? {
            0 => {}
            byte => {
                return Err(DecodeError::UnknownType {
                    port: Self::PORT,
                    channel: Self::CHANNEL,
                    byte,
                });
            }
        }
        r.finish()?;
        Ok(SourceRequest)
    }
}

impl Describe for SourceRequest {
    fn kind(&self) -> &'static str {
        "link_source_request"
    }

    fn fields(&self) -> Vec<Field> {
        vec![]
    }
}

/// Channel 1 reply: exactly 30 bytes, text NUL-padded (the docs say 32; the code sends
/// `CRTP_MAX_DATA_SIZE`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SourceReply {
    /// the raw 30 bytes
    pub bytes: [u8; MAX_DATA],
}

impl SourceReply {
    /// The reply a Crazyflie sends: [`SOURCE_TEXT`] zero-padded.
    pub fn crazyflie() -> SourceReply {
        let mut bytes = [0u8; MAX_DATA];
        bytes[..SOURCE_TEXT.len()].copy_from_slice(SOURCE_TEXT.as_bytes());
        SourceReply { bytes }
    }

    /// The text up to the first NUL, invalid UTF-8 replaced.
    pub fn text(&self) -> String {
        let end = self.bytes.iter().position(|&b| b == 0).unwrap_or(MAX_DATA);
        String::from_utf8_lossy(&self.bytes[..end]).into_owned()
    }

    /// True when the peer is a Crazyflie (cflib's test: the text starts with
    /// [`SOURCE_TEXT`]).
    pub fn is_crazyflie(&self) -> bool {
        self.bytes.starts_with(SOURCE_TEXT.as_bytes())
    }
}

impl Command for SourceReply {
    const PORT: u8 = port::LINK;
    const CHANNEL: u8 = 1;

    fn encode(&self) -> Packet {
        checked_packet(Self::PORT, Self::CHANNEL, &self.bytes)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "link source reply")?;
        let mut r = Reader::new(packet.data(), "link source reply");
        let bytes = r.array::<MAX_DATA>()?;
        r.finish()?;
        Ok(SourceReply { bytes })
    }
}

impl Describe for SourceReply {
    fn kind(&self) -> &'static str {
        "link_source_reply"
    }

    fn fields(&self) -> Vec<Field> {
        vec![Field::new("text", Value::Text(self.text()))]
    }
}

/// Channel 3: the null packet `FF`, sent to poll for downlink data when there is nothing to
/// say. Decoding accepts any null header (`h & 0xF3 == 0xF3`) with no data; null headers with
/// data are radio-chip service packets (safelink `FF 05 01`, …), not this.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct NullPacket;

impl Command for NullPacket {
    const PORT: u8 = port::LINK;
    const CHANNEL: u8 = 3;

    fn encode(&self) -> Packet {
        Packet::NULL
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "null packet")?;
        Reader::new(packet.data(), "null packet").finish()?;
        Ok(NullPacket)
    }
}

impl Describe for NullPacket {
    fn kind(&self) -> &'static str {
        "null"
    }

    fn fields(&self) -> Vec<Field> {
        vec![]
    }
}

/// The 1-byte ack payload a Crazyflie's radio chip sends when it has no downlink packet:
/// `F3 | down << 2` (`F3` or `F7`), `down` being its safelink downlink bit.
pub const fn empty_ack_payload(down: bool) -> u8 {
    0xF3 | ((down as u8) << 2)
}

/// True for an ack payload that carries no CRTP data: empty, or the single null-header byte of
/// [`empty_ack_payload`].
pub fn is_empty_ack(payload: &[u8]) -> bool {
    match payload {
        [] => true,
        [b] => b & 0xF3 == 0xF3,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn vector_9_2_30_and_source_reply() {
        assert_eq!(SourceRequest.encode().to_vec(), [0xFD, 0x00]);
        assert_eq!(
            SourceRequest::decode(&SourceRequest.encode()),
            Ok(SourceRequest)
        );
        let r = SourceReply::crazyflie();
        let v = r.encode().to_vec();
        assert_eq!(v.len(), 31);
        assert_eq!(v[0], 0xFD);
        assert_eq!(&v[1..19], b"Bitcraze Crazyflie");
        assert!(v[19..].iter().all(|&b| b == 0));
        let d = SourceReply::decode(&r.encode()).unwrap();
        assert!(d.is_crazyflie());
        assert_eq!(d.text(), "Bitcraze Crazyflie");
        // A request is not a reply and vice versa.
        assert!(matches!(
            SourceReply::decode(&SourceRequest.encode()),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            SourceRequest::decode(&r.encode()),
            Err(DecodeError::UnknownType { .. })
        ));
    }

    #[test]
    fn null_and_empty_ack() {
        assert_eq!(NullPacket.encode().to_vec(), [0xFF]);
        assert_eq!(NullPacket::decode(&Packet::NULL), Ok(NullPacket));
        let f3 = Packet::try_from(&[0xF3u8][..]).unwrap();
        assert_eq!(NullPacket::decode(&f3), Ok(NullPacket));
        let safelink = Packet::try_from(&[0xFFu8, 0x05, 0x01][..]).unwrap();
        assert!(matches!(
            NullPacket::decode(&safelink),
            Err(DecodeError::Length { .. })
        ));
        assert_eq!(empty_ack_payload(false), 0xF3);
        assert_eq!(empty_ack_payload(true), 0xF7);
        assert!(is_empty_ack(&[0xF3]) && is_empty_ack(&[0xF7]) && is_empty_ack(&[]));
        assert!(!is_empty_ack(&[0x7C]));
        assert!(!is_empty_ack(&[0xF3, 0x00]));
    }

    #[test]
    fn echo_and_sink() {
        let e = LinkEcho::new(b"ping").unwrap();
        assert_eq!(e.encode().to_vec(), b"\xFCping".to_vec());
        assert_eq!(LinkEcho::decode(&e.encode()), Ok(e));
        assert_eq!(
            LinkEcho::new(&[0; 31]),
            Err(PacketError::TooLong { len: 31 })
        );
        let s = LinkSink::new(&[1, 2, 3]).unwrap();
        assert_eq!(s.encode().to_vec(), [0xFE, 1, 2, 3]);
        assert_eq!(LinkSink::decode(&s.encode()), Ok(s));
        assert!(LinkEcho::decode(&s.encode()).is_err());
    }

    proptest! {
        #[test]
        fn round_trips(data in prop::collection::vec(any::<u8>(), 0..=30), reply in any::<[u8; 30]>()) {
            let e = LinkEcho::new(&data).unwrap();
            prop_assert_eq!(LinkEcho::decode(&e.encode()), Ok(e));
            prop_assert_eq!(e.data(), &data[..]);
            let s = LinkSink::new(&data).unwrap();
            prop_assert_eq!(LinkSink::decode(&s.encode()), Ok(s));
            let r = SourceReply { bytes: reply };
            prop_assert_eq!(SourceReply::decode(&r.encode()), Ok(r));
            let _ = r.text();
        }

        #[test]
        fn decode_arbitrary_never_panics(bytes in crate::decode::strategies::raw_packet(&[(15, 0), (15, 1), (15, 2), (15, 3)])) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                if let Ok(m) = LinkEcho::decode(&p) { prop_assert_eq!(m.data(), p.data()); }
                if let Ok(m) = LinkSink::decode(&p) { prop_assert_eq!(m.data(), p.data()); }
                if let Ok(m) = SourceRequest::decode(&p) { let _ = m.fields(); }
                if let Ok(m) = SourceReply::decode(&p) { let _ = m.fields(); }
                if let Ok(m) = NullPacket::decode(&p) { prop_assert!(p.is_null()); let _ = m.fields(); }
                let _ = is_empty_ack(p.data());
            }
        }
    }
}
