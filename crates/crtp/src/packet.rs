//! The CRTP header byte and the packet that carries it.
//!
//! Header layout (crazyflie-firmware: `src/modules/interface/crtp.h`): bits 7-4 port, bits 3-2 the
//! two "link" bits (safelink sequence bits on a safelink radio connection, otherwise reserved;
//! cflib sets both), bits 1-0 channel. At most [`MAX_DATA`] data bytes follow.

use thiserror::Error;

/// Most data bytes a CRTP packet carries after its header (`CRTP_MAX_DATA_SIZE`).
pub const MAX_DATA: usize = 30;

/// Most bytes of a CRTP packet on the wire: header plus [`MAX_DATA`].
pub const MAX_PACKET: usize = MAX_DATA + 1;

/// Errors building or parsing a CRTP packet.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum PacketError {
    /// The input had no header byte.
    #[error("empty CRTP packet: expected at least the header byte")]
    Empty,
    /// More than [`MAX_DATA`] data bytes.
    #[error("CRTP packet carries {len} data bytes; at most 30 are allowed")]
    TooLong {
        /// data bytes given (header excluded)
        len: usize,
    },
    /// A port number above 15.
    #[error("CRTP port {0} out of range 0..=15")]
    BadPort(u8),
    /// A channel number above 3.
    #[error("CRTP channel {0} out of range 0..=3")]
    BadChannel(u8),
    /// A generic setpoint (port 7 channel 0) whose length does not match its type: the firmware
    /// asserts on these and reboots mid-air, so such a packet is never built.
    #[error(
        "generic setpoint type {setpoint_type} must carry {expected} data bytes after the type byte, got {got}"
    )]
    GenericSetpointLength {
        /// the type byte
        setpoint_type: u8,
        /// data bytes after the type byte that the firmware requires
        expected: usize,
        /// data bytes after the type byte given
        got: usize,
    },
    /// A generic setpoint with no type byte, or a type the firmware has no decoder for.
    #[error("generic setpoint has no decoder for type {0:?} (empty packet or unknown type)")]
    GenericSetpointType(Option<u8>),
}

/// CRTP port numbers (crazyflie-firmware: `crtp.h`, enum `CRTPPort`).
pub mod port {
    /// 0: console text from the Crazyflie.
    pub const CONSOLE: u8 = 0;
    /// 2: parameters.
    pub const PARAM: u8 = 2;
    /// 3: legacy roll/pitch/yaw-rate/thrust setpoint.
    pub const SETPOINT: u8 = 3;
    /// 4: memory access.
    pub const MEM: u8 = 4;
    /// 5: logging.
    pub const LOG: u8 = 5;
    /// 6: localization (external position, packed positions, emergency stop).
    pub const LOCALIZATION: u8 = 6;
    /// 7: generic setpoints (channel 0) and meta commands (channel 1).
    pub const SETPOINT_GENERIC: u8 = 7;
    /// 8: high-level commander.
    pub const SETPOINT_HL: u8 = 8;
    /// 9: supervisor (CRTP protocol 12 and later).
    pub const SUPERVISOR: u8 = 9;
    /// 13: platform services (protocol version, legacy arming).
    pub const PLATFORM: u8 = 13;
    /// 14: client-side debug, never sent to a Crazyflie.
    pub const CLIENT_DEBUG: u8 = 14;
    /// 15: link services (echo, source, sink, null).
    pub const LINK: u8 = 15;
}

/// A CRTP header: port, channel and the two link bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Header(u8);

impl Header {
    /// Header for `port` (0..=15) and `channel` (0..=3) with both link bits set, as cflib and
    /// crazyflie_cpp send them (the firmware ignores these bits outside safelink).
    pub fn new(port: u8, channel: u8) -> Result<Header, PacketError> {
        if port > 15 {
            return Err(PacketError::BadPort(port));
        }
        if channel > 3 {
            return Err(PacketError::BadChannel(channel));
        }
        Ok(Header(port << 4 | 0x0C | channel))
    }

    /// Header from its raw byte; every byte is a valid header.
    pub const fn from_byte(byte: u8) -> Header {
        Header(byte)
    }

    /// The raw header byte.
    pub const fn byte(self) -> u8 {
        self.0
    }

    /// Port, 0..=15.
    pub const fn port(self) -> u8 {
        self.0 >> 4
    }

    /// Channel, 0..=3.
    pub const fn channel(self) -> u8 {
        self.0 & 0x03
    }

    /// The two link bits (bit 3 and bit 2), as a value 0..=3 (`up << 1 | down` under safelink).
    pub const fn link_bits(self) -> u8 {
        (self.0 >> 2) & 0x03
    }

    /// This header with the link bits replaced by `bits` (0..=3; higher bits are ignored).
    pub const fn with_link_bits(self, bits: u8) -> Header {
        Header((self.0 & 0xF3) | ((bits & 0x03) << 2))
    }

    /// True for a null packet header: `(h & 0xF3) == 0xF3`, port 15 channel 3, whatever the link
    /// bits (crazyflie-firmware: `CRTP_IS_NULL_PACKET`).
    pub const fn is_null(self) -> bool {
        self.0 & 0xF3 == 0xF3
    }
}

/// A CRTP packet: a header and at most [`MAX_DATA`] data bytes, stored inline (no allocation).
///
/// Every value of this type is sendable: construction refuses generic setpoints whose length
/// the firmware would assert on.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Packet {
    header: Header,
    len: u8,
    data: [u8; MAX_DATA],
}

impl Packet {
    /// The null packet `FF` used to poll the Crazyflie for downlink data.
    pub const NULL: Packet = Packet {
        header: Header(0xFF),
        len: 0,
        data: [0; MAX_DATA],
    };

    /// A packet on `port`/`channel` (link bits set as cflib does) carrying `data`.
    pub fn new(port: u8, channel: u8, data: &[u8]) -> Result<Packet, PacketError> {
        Packet::with_header(Header::new(port, channel)?, data)
    }

    /// A packet with an explicit header byte carrying `data`.
    pub fn with_header(header: Header, data: &[u8]) -> Result<Packet, PacketError> {
        if data.len() > MAX_DATA {
            return Err(PacketError::TooLong { len: data.len() });
        }
        if header.port() == port::SETPOINT_GENERIC && header.channel() == 0 {
            check_generic_setpoint(data)?;
        }
        let mut buf = [0u8; MAX_DATA];
        buf[..data.len()].copy_from_slice(data);
        Ok(Packet {
            header,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// The header.
    pub const fn header(&self) -> Header {
        self.header
    }

    /// Port, 0..=15.
    pub const fn port(&self) -> u8 {
        self.header.port()
    }

    /// Channel, 0..=3.
    pub const fn channel(&self) -> u8 {
        self.header.channel()
    }

    /// The data bytes after the header.
    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }

    /// Number of data bytes after the header.
    pub const fn data_len(&self) -> usize {
        self.len as usize
    }

    /// True for a null packet (see [`Header::is_null`]).
    pub const fn is_null(&self) -> bool {
        self.header.is_null()
    }

    /// This packet with its link bits replaced (used by the safelink state machine).
    pub const fn with_link_bits(mut self, bits: u8) -> Packet {
        self.header = self.header.with_link_bits(bits);
        self
    }

    /// Write header and data into `out`; returns the number of bytes written (1..=31), or
    /// `None` if `out` is too short.
    pub fn write_to(&self, out: &mut [u8]) -> Option<usize> {
        let n = 1 + self.len as usize;
        let dst = out.get_mut(..n)?;
        dst[0] = self.header.byte();
        dst[1..].copy_from_slice(self.data());
        Some(n)
    }

    /// Header and data as a fixed buffer plus its used length.
    pub fn to_bytes(&self) -> ([u8; MAX_PACKET], usize) {
        let mut buf = [0u8; MAX_PACKET];
        buf[0] = self.header.byte();
        buf[1..1 + self.len as usize].copy_from_slice(self.data());
        (buf, 1 + self.len as usize)
    }

    /// Header and data as a vector.
    pub fn to_vec(&self) -> Vec<u8> {
        let (buf, n) = self.to_bytes();
        buf[..n].to_vec()
    }
}

impl std::fmt::Debug for Packet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Packet {{ port: {}, channel: {}, link: {}, data: [",
            self.port(),
            self.channel(),
            self.header.link_bits()
        )?;
        for (i, b) in self.data().iter().enumerate() {
            if i > 0 {
                f.write_str(" ")?;
            }
            write!(f, "{b:02x}")?;
        }
        f.write_str("] }")
    }
}

impl TryFrom<&[u8]> for Packet {
    type Error = PacketError;

    /// Parse header and data from raw bytes; never panics.
    fn try_from(bytes: &[u8]) -> Result<Packet, PacketError> {
        let (&h, data) = bytes.split_first().ok_or(PacketError::Empty)?;
        Packet::with_header(Header::from_byte(h), data)
    }
}

/// Exact data length after the type byte that the firmware's decoder for generic setpoint
/// `setpoint_type` accepts, given the first data byte (only CPPM depends on it). `None` for a
/// type without a decoder.
///
/// Source: crazyflie-firmware `src/modules/src/crtp_commander_generic.c`: every decoder but
/// stop and position asserts `datalen == sizeof(packet)`; CPPM asserts `9 + 2 * numAux`.
/// Stop and position do not assert; we still send them at their natural size.
pub fn generic_setpoint_data_len(setpoint_type: u8, first_data_byte: Option<u8>) -> Option<usize> {
    match setpoint_type {
        0 => Some(0),
        1 | 2 | 4 | 5 | 7 | 8 | 9 | 10 => Some(16),
        3 => {
            let aux = first_data_byte.map_or(0, |b| (b & 0x0F) as usize);
            // numAux above 10 would read past the firmware's struct: no valid length exists.
            (aux <= 10).then_some(9 + 2 * aux)
        }
        6 => Some(28),
        11 => Some(15),
        _ => None,
    }
}

fn check_generic_setpoint(data: &[u8]) -> Result<(), PacketError> {
    let (&ty, rest) = data
        .split_first()
        .ok_or(PacketError::GenericSetpointType(None))?;
    let expected = generic_setpoint_data_len(ty, rest.first().copied())
        .ok_or(PacketError::GenericSetpointType(Some(ty)))?;
    if rest.len() != expected {
        return Err(PacketError::GenericSetpointLength {
            setpoint_type: ty,
            expected,
            got: rest.len(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn header_fields() {
        let h = Header::new(7, 0).unwrap();
        assert_eq!(h.byte(), 0x7C);
        assert_eq!((h.port(), h.channel(), h.link_bits()), (7, 0, 3));
        assert_eq!(h.with_link_bits(0).byte(), 0x70);
        assert!(Header::from_byte(0xF3).is_null());
        assert!(Header::from_byte(0xFF).is_null());
        assert!(!Header::from_byte(0xF2).is_null());
        assert_eq!(Header::new(16, 0), Err(PacketError::BadPort(16)));
        assert_eq!(Header::new(0, 4), Err(PacketError::BadChannel(4)));
    }

    #[test]
    fn packet_limits() {
        assert_eq!(Packet::try_from(&[][..]), Err(PacketError::Empty));
        let long = [0u8; 32];
        assert_eq!(
            Packet::try_from(&long[..]),
            Err(PacketError::TooLong { len: 31 })
        );
        let p = Packet::try_from(&long[..31]).unwrap();
        assert_eq!(p.data_len(), 30);
        assert_eq!(Packet::NULL.to_vec(), vec![0xFF]);
    }

    #[test]
    fn wrong_length_generic_setpoint_cannot_be_built() {
        // A velocity-world setpoint one byte short: the firmware would assert and reboot.
        let short = [8u8; 16];
        assert_eq!(
            Packet::new(7, 0, &short),
            Err(PacketError::GenericSetpointLength {
                setpoint_type: 8,
                expected: 16,
                got: 15
            })
        );
        assert_eq!(
            Packet::new(7, 0, &[]),
            Err(PacketError::GenericSetpointType(None))
        );
        assert_eq!(
            Packet::new(7, 0, &[12]),
            Err(PacketError::GenericSetpointType(Some(12)))
        );
        // Same bytes through the parser are refused too.
        let mut raw = vec![0x7C];
        raw.extend_from_slice(&short);
        assert!(Packet::try_from(&raw[..]).is_err());
        // CPPM with two aux channels: 9 + 4 bytes after the type.
        let mut cppm = vec![3u8, 0x02];
        cppm.extend_from_slice(&[0u8; 12]);
        assert!(Packet::new(7, 0, &cppm).is_ok());
        cppm.push(0);
        assert!(Packet::new(7, 0, &cppm).is_err());
        // Meta channel is not a setpoint.
        assert!(Packet::new(7, 1, &[0, 0, 0, 0, 0]).is_ok());
    }

    proptest! {
        #[test]
        fn parse_never_panics_and_round_trips(bytes in proptest::collection::vec(any::<u8>(), 0..40)) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                prop_assert_eq!(p.to_vec(), bytes.clone());
                let mut out = [0u8; MAX_PACKET];
                let n = p.write_to(&mut out).unwrap();
                prop_assert_eq!(&out[..n], &bytes[..]);
            }
        }
    }
}
