//! A minimal pcapng reader: the UDP datagrams of a capture, for replaying recorded NatNet
//! sessions (the fixtures come as `traffic.pcapng`).
//!
//! pcapng is a sequence of blocks `u32 type, u32 total length, body, u32 total length`, in the
//! byte order set by the section header's magic `0x1A2B3C4D` (pcapng specification,
//! draft-ietf-opsawg-pcapng). Read here: section header (0x0A0D0D0A), interface description
//! (1; link type and the `if_tsresol` option), enhanced packet (6) and simple packet (3)
//! blocks; other blocks are skipped by their length. Link types: Ethernet (1, with 802.1Q
//! tags) and raw IPv4 (101, 228). Only unfragmented IPv4 UDP packets are returned; the rest are
//! counted in [`Capture::skipped`].

use std::net::{Ipv4Addr, SocketAddrV4};
use std::time::Duration;

use crate::error::DecodeError;
use crate::wire::{Endian, Reader};

/// One UDP datagram from a capture.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UdpDatagram {
    /// capture time stamp, since the Unix epoch (capture host's wall clock)
    pub time: Duration,
    /// sender address
    pub src: SocketAddrV4,
    /// destination address (a multicast group for NatNet frames)
    pub dst: SocketAddrV4,
    /// UDP payload
    pub payload: Vec<u8>,
}

/// The UDP datagrams of a capture file, in capture order.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Capture {
    /// the datagrams
    pub datagrams: Vec<UdpDatagram>,
    /// packets that were not unfragmented IPv4 UDP (ARP, TCP, fragments, ...)
    pub skipped: usize,
}

const SHB: u32 = 0x0A0D_0D0A;
const IDB: u32 = 1;
const SPB: u32 = 3;
const EPB: u32 = 6;
const BYTE_ORDER_MAGIC: u32 = 0x1A2B_3C4D;

#[derive(Debug, Clone, Copy)]
struct Interface {
    link_type: u16,
    /// time-stamp units per second
    units_per_sec: u64,
}

/// Parse a whole pcapng file. Errors carry the file offset; a file cut inside a block is an
/// error at that block (see [`parse_whole_blocks`] to keep the blocks before it).
pub fn parse(file: &[u8]) -> Result<Capture, DecodeError> {
    match parse_whole_blocks(file)? {
        (capture, None) => Ok(capture),
        (_, Some(cut)) => Err(cut),
    }
}

/// Parse the whole blocks of a capture that may have been cut short (the capture was stopped
/// by a kill, the disk filled up): the datagrams before the cut, and the cut as
/// [`DecodeError::Truncated`] naming the offset of the incomplete block (`None` when the file
/// ends on a block boundary). A block that is not the last one and is bad is an error.
pub fn parse_whole_blocks(file: &[u8]) -> Result<(Capture, Option<DecodeError>), DecodeError> {
    let mut out = Capture::default();
    let mut interfaces: Vec<Interface> = Vec::new();
    let mut endian = Endian::Little;
    let mut pos = 0usize;
    while pos < file.len() {
        let rest = file.get(pos..).unwrap_or(&[]);
        if pos > 0 && rest.len() < 12 {
            // Less than the smallest block: cut inside the last block's header.
            return Ok((out, Some(cut(pos, 12, rest.len()))));
        }
        let mut head = Reader::new(rest, Endian::Little, "pcapng block");
        let raw_type = head.u32().map_err(|e| e.shifted(pos))?;
        if raw_type == SHB {
            // The section header fixes the byte order for itself and what follows.
            let mut r = Reader::new(rest, Endian::Little, "pcapng section header");
            r.skip(8).map_err(|e| e.shifted(pos))?;
            let magic = r.u32().map_err(|e| e.shifted(pos))?;
            endian = match magic {
                BYTE_ORDER_MAGIC => Endian::Little,
                m if m.swap_bytes() == BYTE_ORDER_MAGIC => Endian::Big,
                m => {
                    return Err(DecodeError::Invalid {
                        what: "pcapng section header",
                        offset: pos + 8,
                        reason: format!("byte-order magic {m:#010x}"),
                    });
                }
            };
            interfaces.clear();
        } else if pos == 0 {
            return Err(DecodeError::Invalid {
                what: "pcapng",
                offset: 0,
                reason: "file does not start with a section header block".into(),
            });
        }
        let mut r = Reader::new(rest, endian, "pcapng block");
        let block_type = r.u32().map_err(|e| e.shifted(pos))?;
        let total = r.u32().map_err(|e| e.shifted(pos))? as usize;
        if pos > 0 && total >= 12 && total % 4 == 0 && total > rest.len() {
            // A well-formed length running past the end of the file: the last block was cut.
            return Ok((out, Some(cut(pos, total, rest.len()))));
        }
        if total < 12 || total % 4 != 0 || total > rest.len() {
            return Err(DecodeError::Invalid {
                what: "pcapng block",
                offset: pos + 4,
                reason: format!("block length {total} (file has {} bytes left)", rest.len()),
            });
        }
        let body = rest.get(8..total - 4).unwrap_or(&[]);
        let mut tail = Reader::new(
            rest.get(total - 4..total).unwrap_or(&[]),
            endian,
            "pcapng block trailer",
        );
        if tail.u32().map_err(|e| e.shifted(pos + total - 4))? as usize != total {
            return Err(DecodeError::Invalid {
                what: "pcapng block",
                offset: pos + total - 4,
                reason: "trailing length differs from the leading one".into(),
            });
        }
        let body_at = pos + 8;
        match block_type {
            IDB => interfaces.push(interface(body, endian).map_err(|e| e.shifted(body_at))?),
            EPB => {
                let mut b = Reader::new(body, endian, "pcapng enhanced packet");
                let id = b.u32().map_err(|e| e.shifted(body_at))? as usize;
                let hi = u64::from(b.u32().map_err(|e| e.shifted(body_at))?);
                let lo = u64::from(b.u32().map_err(|e| e.shifted(body_at))?);
                let cap = b.u32().map_err(|e| e.shifted(body_at))? as usize;
                b.u32().map_err(|e| e.shifted(body_at))?;
                let data = b.bytes(cap).map_err(|e| e.shifted(body_at))?;
                let iface = interfaces
                    .get(id)
                    .copied()
                    .ok_or_else(|| DecodeError::Invalid {
                        what: "pcapng enhanced packet",
                        offset: body_at,
                        reason: format!("interface {id} not described"),
                    })?;
                let ts = (hi << 32) | lo;
                let time = Duration::from_secs(ts / iface.units_per_sec)
                    + Duration::from_nanos(
                        ((ts % iface.units_per_sec) as u128 * 1_000_000_000
                            / u128::from(iface.units_per_sec)) as u64,
                    );
                push_packet(&mut out, iface.link_type, data, time, body_at + 20)?;
            }
            SPB => {
                let iface = interfaces
                    .first()
                    .copied()
                    .ok_or_else(|| DecodeError::Invalid {
                        what: "pcapng simple packet",
                        offset: body_at,
                        reason: "no interface described".into(),
                    })?;
                let mut b = Reader::new(body, endian, "pcapng simple packet");
                let orig = b.u32().map_err(|e| e.shifted(body_at))? as usize;
                let data = b
                    .bytes(orig.min(b.remaining()))
                    .map_err(|e| e.shifted(body_at))?;
                push_packet(&mut out, iface.link_type, data, Duration::ZERO, body_at + 4)?;
            }
            _ => {}
        }
        pos += total;
    }
    Ok((out, None))
}

/// The cut at the end of a capture: the block at `offset` needs `needed` bytes, has `available`.
fn cut(offset: usize, needed: usize, available: usize) -> DecodeError {
    DecodeError::Truncated {
        what: "pcapng block",
        offset,
        needed,
        available,
    }
}

fn interface(body: &[u8], endian: Endian) -> Result<Interface, DecodeError> {
    let mut r = Reader::new(body, endian, "pcapng interface description");
    let link_type = r.u16()?;
    r.skip(6)?;
    let mut units_per_sec = 1_000_000u64;
    while r.remaining() >= 4 {
        let code = r.u16()?;
        let len = usize::from(r.u16()?);
        let at = r.offset();
        let value = r.bytes(len)?;
        r.skip((4 - len % 4) % 4)?;
        match (code, value.first()) {
            (0, _) => break,
            (9, Some(&v)) => {
                let exp = u32::from(v & 0x7f);
                let base: u64 = if v & 0x80 != 0 { 2 } else { 10 };
                units_per_sec = base
                    .checked_pow(exp)
                    .filter(|&u| u > 0)
                    .ok_or_else(|| r.invalid(at, format!("if_tsresol {v:#04x} out of range")))?;
            }
            _ => {}
        }
    }
    Ok(Interface {
        link_type,
        units_per_sec,
    })
}

fn push_packet(
    out: &mut Capture,
    link_type: u16,
    data: &[u8],
    time: Duration,
    at: usize,
) -> Result<(), DecodeError> {
    match udp(link_type, data).map_err(|e| e.shifted(at))? {
        Some((src, dst, payload)) => out.datagrams.push(UdpDatagram {
            time,
            src,
            dst,
            payload: payload.to_vec(),
        }),
        None => out.skipped += 1,
    }
    Ok(())
}

/// Source, destination and payload of a UDP datagram.
type UdpParts<'a> = (SocketAddrV4, SocketAddrV4, &'a [u8]);

/// The UDP datagram in a link-layer frame, if it is unfragmented IPv4 UDP.
fn udp(link_type: u16, frame: &[u8]) -> Result<Option<UdpParts<'_>>, DecodeError> {
    let mut r = Reader::new(frame, Endian::Big, "Ethernet frame");
    match link_type {
        1 => {
            r.skip(12)?;
            let mut ethertype = r.u16()?;
            while ethertype == 0x8100 || ethertype == 0x88a8 {
                r.skip(2)?;
                ethertype = r.u16()?;
            }
            if ethertype != 0x0800 {
                return Ok(None);
            }
        }
        101 | 228 => {}
        other => return Err(r.invalid(0, format!("unsupported link type {other}"))),
    }
    r.context("IPv4 header");
    let ip_at = r.offset();
    let vihl = r.u8()?;
    if vihl >> 4 != 4 {
        return Ok(None);
    }
    let ihl = usize::from(vihl & 0x0f) * 4;
    if ihl < 20 {
        return Err(r.invalid(ip_at, format!("IPv4 header length {ihl}")));
    }
    r.skip(1)?;
    let total = usize::from(r.u16()?);
    r.skip(2)?;
    let frag = r.u16()?;
    r.skip(1)?;
    let proto = r.u8()?;
    r.skip(2)?;
    let src = Ipv4Addr::from(r.u32()?);
    let dst = Ipv4Addr::from(r.u32()?);
    r.skip(ihl - 20)?;
    if proto != 17 || frag & 0x3fff != 0 {
        return Ok(None);
    }
    r.context("UDP header");
    let udp_at = r.offset();
    let sport = r.u16()?;
    let dport = r.u16()?;
    let len = usize::from(r.u16()?);
    r.skip(2)?;
    if len < 8 || total < ihl + len {
        return Err(r.invalid(
            udp_at,
            format!("UDP length {len} inconsistent with IPv4 length {total}"),
        ));
    }
    let payload = r.bytes(len - 8)?;
    Ok(Some((
        SocketAddrV4::new(src, sport),
        SocketAddrV4::new(dst, dport),
        payload,
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::Writer;

    fn block(t: u32, body: &[u8]) -> Vec<u8> {
        let total = 12 + body.len().div_ceil(4) * 4;
        let mut w = Writer::new(Endian::Little);
        w.u32(t).u32(total as u32).bytes(body);
        while w.len() < total - 4 {
            w.u8(0);
        }
        w.u32(total as u32);
        w.into_vec()
    }

    fn udp_frame(payload: &[u8]) -> Vec<u8> {
        let mut w = Writer::new(Endian::Big);
        w.bytes(&[0xff; 12]).u16(0x0800);
        w.u8(0x45)
            .u8(0)
            .u16(28 + payload.len() as u16)
            .u16(0)
            .u16(0)
            .u8(64)
            .u8(17)
            .u16(0);
        w.bytes(&[127, 0, 0, 1]).bytes(&[239, 255, 42, 99]);
        w.u16(1511)
            .u16(1511)
            .u16(8 + payload.len() as u16)
            .u16(0)
            .bytes(payload);
        w.into_vec()
    }

    fn file(payload: &[u8]) -> Vec<u8> {
        let mut shb = Writer::new(Endian::Little);
        shb.u32(BYTE_ORDER_MAGIC).u16(1).u16(0).u64(u64::MAX);
        let mut idb = Writer::new(Endian::Little);
        idb.u16(1).u16(0).u32(65535);
        let frame = udp_frame(payload);
        let mut epb = Writer::new(Endian::Little);
        epb.u32(0)
            .u32(0)
            .u32(2_500_000)
            .u32(frame.len() as u32)
            .u32(frame.len() as u32)
            .bytes(&frame);
        let mut f = block(SHB, &shb.into_vec());
        f.extend(block(IDB, &idb.into_vec()));
        f.extend(block(EPB, &epb.into_vec()));
        f
    }

    #[test]
    fn reads_a_udp_datagram() {
        let c = parse(&file(b"hello")).unwrap();
        assert_eq!(c.skipped, 0);
        let d = &c.datagrams[0];
        assert_eq!(d.payload, b"hello");
        assert_eq!(d.dst, "239.255.42.99:1511".parse().unwrap());
        assert_eq!(d.time, Duration::from_millis(2500));
    }

    #[test]
    fn errors_name_file_offsets() {
        let f = file(b"hello");
        let e = parse(&f[..f.len() - 3]).unwrap_err();
        assert!(e.offset() > 0, "{e}");
        assert!(
            parse(&[1, 0, 0, 0, 12, 0, 0, 0, 12, 0, 0, 0])
                .unwrap_err()
                .to_string()
                .contains("section header")
        );
    }

    #[test]
    fn a_capture_cut_in_its_last_block_keeps_the_blocks_before() {
        let one = file(b"hello");
        // The last block of `file` is its packet block: append another one, then cut it.
        let two = file(b"world");
        let epb_len = 12 + 20 + udp_frame(b"world").len().div_ceil(4) * 4;
        let mut f = one.clone();
        f.extend(&two[two.len() - epb_len..]);
        assert_eq!(parse(&f).unwrap().datagrams.len(), 2);
        let second = one.len();
        for end in second + 1..f.len() {
            let (c, cut) = parse_whole_blocks(&f[..end]).unwrap();
            assert_eq!(c.datagrams.len(), 1, "cut at {end}");
            let cut = cut.unwrap();
            assert_eq!(cut.offset(), second, "cut at {end}: {cut}");
            assert!(matches!(cut, DecodeError::Truncated { .. }), "{cut}");
            assert_eq!(parse(&f[..end]).unwrap_err(), cut);
        }
        assert_eq!(parse_whole_blocks(&f[..second]).unwrap().1, None);
    }
}
