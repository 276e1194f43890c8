//! Port 2: the parameter subsystem: value types, messages and the [`ParamClient`] state
//! machine.
//!
//! Channels (crazyflie-firmware: src/modules/interface/param.h `TOC_CH`..`MISC_CH`,
//! src/modules/src/param_logic.c):
//!
//! | ch | request | reply |
//! |---|---|---|
//! | 0 | TOC (see [`crate::toc`]) | |
//! | 1 | read `id u16` | `id u16, status u8, value` (status 0), or `id u16, ENOENT` |
//! | 2 | write `id u16, value` | the request echoed; unknown id: `id u16, ENOENT`; read-only: **no reply** |
//! | 3 | `00 group\0 name\0 type value` SET_BY_NAME | `00 group\0 name\0 errno` |
//! | 3 | (CF → host) `01, id u16, value` VALUE_UPDATED | |
//! | 3 | `07, id u16` GET_EXTENDED_TYPE_V2 | `07, id u16, 00, ext u8`, or `07, id u16, errno` |
//! | 3 | `08, id u16` GET_DEFAULT_VALUE_V2 | `08, id u16, 00, value`, or `08, id u16, errno` |
//!
//! The firmware only switches read and write to 16-bit ids once a client has sent the TOC
//! GET_INFO_V2 request (older firmware kept a `useV2` flag; current firmware is V2 only), so
//! [`ParamClient`] always starts with it, even when the TOC then comes from the cache.
//! Firmware errors (crazyflie-firmware: param_logic.c `paramWriteByNameProcess`): ENOENT 2
//! unknown name, EINVAL 22 type mismatch (the type sent must equal the TOC type without the
//! core, read-only and extended bits), EACCES 13 read-only.

use std::collections::{HashMap, VecDeque};

use streamline_core::Timestamp;
use thiserror::Error;

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::log::{f16_to_f32, f32_to_f16};
use crate::packet::{MAX_DATA, Packet, port};
use crate::toc::{
    RetryPolicy, Step, Toc, TocCache, TocError, TocFetcher, TocFetcherConfig, errno_meaning, finish,
};
use crate::wire::{Reader, Writer};

/// Channel of read requests and replies.
pub const READ_CHANNEL: u8 = 1;
/// Channel of write requests and their echoes.
pub const WRITE_CHANNEL: u8 = 2;
/// Channel of the miscellaneous commands.
pub const MISC_CHANNEL: u8 = 3;

/// Misc command: set a parameter by `group.name`.
pub const MISC_SET_BY_NAME: u8 = 0;
/// Misc message: the Crazyflie changed a parameter itself.
pub const MISC_VALUE_UPDATED: u8 = 1;
/// Misc command: extended type (persistence) of a parameter, V2 layout.
pub const MISC_GET_EXTENDED_TYPE_V2: u8 = 7;
/// Misc command: firmware default value of a parameter, V2 layout.
pub const MISC_GET_DEFAULT_VALUE_V2: u8 = 8;

/// errno: no such parameter.
pub const ENOENT: u8 = 2;
/// errno: parameter is read-only.
pub const EACCES: u8 = 13;
/// errno: type byte does not match the parameter.
pub const EINVAL: u8 = 22;

/// A parameter type byte from the TOC (crazyflie-firmware: src/modules/interface/param.h).
///
/// Bits 0-1 size (1, 2, 4, 8 bytes), bit 2 float, bit 3 unsigned, bit 4 extended (has an
/// extended type, e.g. persistent), bit 5 core, bit 6 read-only.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamType(pub u8);

impl ParamType {
    /// Size of the value in bytes.
    pub const fn size(self) -> usize {
        1 << (self.0 & 0x03)
    }
    /// Floating-point value.
    pub const fn is_float(self) -> bool {
        self.0 & 0x04 != 0
    }
    /// Unsigned integer.
    pub const fn is_unsigned(self) -> bool {
        self.0 & 0x08 != 0
    }
    /// Has an extended type (query it with GET_EXTENDED_TYPE_V2).
    pub const fn is_extended(self) -> bool {
        self.0 & 0x10 != 0
    }
    /// Core parameter (part of the stable API).
    pub const fn is_core(self) -> bool {
        self.0 & 0x20 != 0
    }
    /// Read-only: writes get no reply and change nothing.
    pub const fn is_read_only(self) -> bool {
        self.0 & 0x40 != 0
    }
    /// The value kind, if bits 0-3 name one.
    pub const fn kind(self) -> Option<ParamKind> {
        ParamKind::from_code(self.0 & 0x0F)
    }
}

/// The kind of a parameter value: bits 0-3 of the type byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ParamKind {
    /// 0x08
    U8,
    /// 0x09
    U16,
    /// 0x0A
    U32,
    /// 0x0B
    U64,
    /// 0x00
    I8,
    /// 0x01
    I16,
    /// 0x02
    I32,
    /// 0x03
    I64,
    /// 0x05: IEEE half precision
    F16,
    /// 0x06
    F32,
    /// 0x07
    F64,
}

impl ParamKind {
    /// The kind for a 4-bit type code (0x04 and 0x0C..0x0F name none).
    pub const fn from_code(code: u8) -> Option<ParamKind> {
        Some(match code {
            0x08 => ParamKind::U8,
            0x09 => ParamKind::U16,
            0x0A => ParamKind::U32,
            0x0B => ParamKind::U64,
            0x00 => ParamKind::I8,
            0x01 => ParamKind::I16,
            0x02 => ParamKind::I32,
            0x03 => ParamKind::I64,
            0x05 => ParamKind::F16,
            0x06 => ParamKind::F32,
            0x07 => ParamKind::F64,
            _ => return None,
        })
    }

    /// The 4-bit type code, as SET_BY_NAME sends it.
    pub const fn code(self) -> u8 {
        match self {
            ParamKind::U8 => 0x08,
            ParamKind::U16 => 0x09,
            ParamKind::U32 => 0x0A,
            ParamKind::U64 => 0x0B,
            ParamKind::I8 => 0x00,
            ParamKind::I16 => 0x01,
            ParamKind::I32 => 0x02,
            ParamKind::I64 => 0x03,
            ParamKind::F16 => 0x05,
            ParamKind::F32 => 0x06,
            ParamKind::F64 => 0x07,
        }
    }

    /// Value size in bytes.
    pub const fn size(self) -> usize {
        1 << (self.code() & 0x03)
    }

    /// C name as cflib prints it.
    pub const fn name(self) -> &'static str {
        match self {
            ParamKind::U8 => "uint8_t",
            ParamKind::U16 => "uint16_t",
            ParamKind::U32 => "uint32_t",
            ParamKind::U64 => "uint64_t",
            ParamKind::I8 => "int8_t",
            ParamKind::I16 => "int16_t",
            ParamKind::I32 => "int32_t",
            ParamKind::I64 => "int64_t",
            ParamKind::F16 => "FP16",
            ParamKind::F32 => "float",
            ParamKind::F64 => "double",
        }
    }
}

impl std::fmt::Display for ParamKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A typed parameter value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamValue {
    /// uint8_t
    U8(u8),
    /// uint16_t
    U16(u16),
    /// uint32_t
    U32(u32),
    /// uint64_t
    U64(u64),
    /// int8_t
    I8(i8),
    /// int16_t
    I16(i16),
    /// int32_t
    I32(i32),
    /// int64_t
    I64(i64),
    /// half float, raw IEEE 754 binary16 bits (see [`ParamValue::as_f64`])
    F16(u16),
    /// float
    F32(f32),
    /// double
    F64(f64),
}

impl ParamValue {
    /// The value's kind.
    pub const fn kind(&self) -> ParamKind {
        match self {
            ParamValue::U8(_) => ParamKind::U8,
            ParamValue::U16(_) => ParamKind::U16,
            ParamValue::U32(_) => ParamKind::U32,
            ParamValue::U64(_) => ParamKind::U64,
            ParamValue::I8(_) => ParamKind::I8,
            ParamValue::I16(_) => ParamKind::I16,
            ParamValue::I32(_) => ParamKind::I32,
            ParamValue::I64(_) => ParamKind::I64,
            ParamValue::F16(_) => ParamKind::F16,
            ParamValue::F32(_) => ParamKind::F32,
            ParamValue::F64(_) => ParamKind::F64,
        }
    }

    /// Little-endian wire bytes.
    pub fn to_raw(&self) -> RawValue {
        let mut buf = [0u8; 8];
        let n = self.kind().size();
        let bytes: [u8; 8] = match *self {
            ParamValue::U8(v) => u64::from(v).to_le_bytes(),
            ParamValue::U16(v) => u64::from(v).to_le_bytes(),
            ParamValue::U32(v) => u64::from(v).to_le_bytes(),
            ParamValue::U64(v) => v.to_le_bytes(),
            ParamValue::I8(v) => i64::from(v).to_le_bytes(),
            ParamValue::I16(v) => i64::from(v).to_le_bytes(),
            ParamValue::I32(v) => i64::from(v).to_le_bytes(),
            ParamValue::I64(v) => v.to_le_bytes(),
            ParamValue::F16(v) => u64::from(v).to_le_bytes(),
            ParamValue::F32(v) => u64::from(v.to_bits()).to_le_bytes(),
            ParamValue::F64(v) => v.to_le_bytes(),
        };
        buf[..n].copy_from_slice(&bytes[..n]);
        RawValue { len: n as u8, buf }
    }

    /// Decode `bytes` as a value of `kind`; the length must match exactly.
    pub fn decode(kind: ParamKind, bytes: &[u8]) -> Result<ParamValue, DecodeError> {
        let mut r = Reader::new(bytes, "param value");
        let v = match kind {
            ParamKind::U8 => ParamValue::U8(r.u8()?),
            ParamKind::U16 => ParamValue::U16(r.u16()?),
            ParamKind::U32 => ParamValue::U32(r.u32()?),
            ParamKind::U64 => ParamValue::U64(r.u64()?),
            ParamKind::I8 => ParamValue::I8(r.i8()?),
            ParamKind::I16 => ParamValue::I16(r.i16()?),
            ParamKind::I32 => ParamValue::I32(r.i32()?),
            ParamKind::I64 => ParamValue::I64(r.i64()?),
            ParamKind::F16 => ParamValue::F16(r.u16()?),
            ParamKind::F32 => ParamValue::F32(r.f32()?),
            ParamKind::F64 => ParamValue::F64(r.f64()?),
        };
        r.finish()?;
        Ok(v)
    }

    /// The value as a double (64-bit integers above 2^53 lose precision).
    pub fn as_f64(&self) -> f64 {
        match *self {
            ParamValue::U8(v) => v.into(),
            ParamValue::U16(v) => v.into(),
            ParamValue::U32(v) => v.into(),
            ParamValue::U64(v) => v as f64,
            ParamValue::I8(v) => v.into(),
            ParamValue::I16(v) => v.into(),
            ParamValue::I32(v) => v.into(),
            ParamValue::I64(v) => v as f64,
            ParamValue::F16(v) => f16_to_f32(v).into(),
            ParamValue::F32(v) => v.into(),
            ParamValue::F64(v) => v,
        }
    }

    /// `v` as a value of `kind`; `None` if an integer kind cannot hold it exactly (fraction,
    /// out of range, NaN). Floats are rounded to the kind's precision.
    pub fn from_f64(kind: ParamKind, v: f64) -> Option<ParamValue> {
        fn int<T: TryFrom<i128>>(v: f64) -> Option<T> {
            if v.fract() != 0.0 || !v.is_finite() || v.abs() > 1.9e19 {
                return None;
            }
            T::try_from(v as i128).ok()
        }
        Some(match kind {
            ParamKind::U8 => ParamValue::U8(int(v)?),
            ParamKind::U16 => ParamValue::U16(int(v)?),
            ParamKind::U32 => ParamValue::U32(int(v)?),
            ParamKind::U64 => ParamValue::U64(int(v)?),
            ParamKind::I8 => ParamValue::I8(int(v)?),
            ParamKind::I16 => ParamValue::I16(int(v)?),
            ParamKind::I32 => ParamValue::I32(int(v)?),
            ParamKind::I64 => ParamValue::I64(int(v)?),
            ParamKind::F16 => ParamValue::F16(f32_to_f16(v as f32)),
            ParamKind::F32 => ParamValue::F32(v as f32),
            ParamKind::F64 => ParamValue::F64(v),
        })
    }
}

impl std::fmt::Display for ParamValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            ParamValue::U8(v) => write!(f, "{v}"),
            ParamValue::U16(v) => write!(f, "{v}"),
            ParamValue::U32(v) => write!(f, "{v}"),
            ParamValue::U64(v) => write!(f, "{v}"),
            ParamValue::I8(v) => write!(f, "{v}"),
            ParamValue::I16(v) => write!(f, "{v}"),
            ParamValue::I32(v) => write!(f, "{v}"),
            ParamValue::I64(v) => write!(f, "{v}"),
            ParamValue::F16(v) => write!(f, "{}", f16_to_f32(v)),
            ParamValue::F32(v) => write!(f, "{v}"),
            ParamValue::F64(v) => write!(f, "{v}"),
        }
    }
}

/// Value bytes as they travel, before the TOC type gives them meaning: at most 8 bytes.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct RawValue {
    len: u8,
    buf: [u8; 8],
}

impl RawValue {
    /// Most bytes a parameter value has.
    pub const MAX: usize = 8;

    /// Wrap `bytes`; `None` if longer than [`RawValue::MAX`].
    pub fn new(bytes: &[u8]) -> Option<RawValue> {
        if bytes.len() > Self::MAX {
            return None;
        }
        let mut buf = [0u8; 8];
        buf[..bytes.len()].copy_from_slice(bytes);
        Some(RawValue {
            len: bytes.len() as u8,
            buf,
        })
    }

    /// The bytes.
    pub fn as_slice(&self) -> &[u8] {
        self.buf.get(..self.len as usize).unwrap_or(&[])
    }

    /// Number of bytes.
    pub fn len(&self) -> usize {
        self.len as usize
    }

    /// True if empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn read_rest(r: &mut Reader<'_>, what: &'static str) -> Result<RawValue, DecodeError> {
        let offset = r.offset();
        let rest = r.remaining();
        let v = RawValue::new(rest).ok_or(DecodeError::Invalid {
            what,
            offset,
            reason: "value longer than 8 bytes",
        })?;
        r.bytes(rest.len())?;
        Ok(v)
    }
}

impl std::fmt::Debug for RawValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RawValue({:02x?})", self.as_slice())
    }
}

fn id_field(id: u16) -> Field {
    Field::new("id", Value::Int(id.into()))
}

fn bytes_field(name: &'static str, v: &RawValue) -> Field {
    Field::new(name, Value::Bytes(v.as_slice().to_vec()))
}

crate::toc::toc_port_messages!(ParamTocRequest, ParamTocReply, port::PARAM, false, "param");

/// Port 2 channel 1 request: read parameter `id` (exactly 2 data bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamReadRequest {
    /// parameter id
    pub id: u16,
}

impl Command for ParamReadRequest {
    const PORT: u8 = port::PARAM;
    const CHANNEL: u8 = READ_CHANNEL;
    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u16(self.id);
        finish(&w, Self::PORT, Self::CHANNEL)
    }
    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "param read request")?;
        let mut r = Reader::new(packet.data(), "param read request");
        let id = r.u16()?;
        r.finish()?;
        Ok(ParamReadRequest { id })
    }
}

impl Describe for ParamReadRequest {
    fn kind(&self) -> &'static str {
        "param_read"
    }
    fn fields(&self) -> Vec<Field> {
        vec![id_field(self.id)]
    }
}

/// Port 2 channel 1 reply: `id u16, status u8, value` — status 0 with the value, or an errno
/// (ENOENT for an unknown id) and no value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamReadReply {
    /// parameter id
    pub id: u16,
    /// 0 on success, else an errno
    pub status: u8,
    /// value bytes (empty on error)
    pub value: RawValue,
}

impl Command for ParamReadReply {
    const PORT: u8 = port::PARAM;
    const CHANNEL: u8 = READ_CHANNEL;
    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u16(self.id).u8(self.status).bytes(self.value.as_slice());
        finish(&w, Self::PORT, Self::CHANNEL)
    }
    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        const WHAT: &str = "param read reply";
        Self::check_port(packet, WHAT)?;
        let mut r = Reader::new(packet.data(), WHAT);
        let id = r.u16()?;
        let status = r.u8()?;
        let value = RawValue::read_rest(&mut r, WHAT)?;
        Ok(ParamReadReply { id, status, value })
    }
}

impl Describe for ParamReadReply {
    fn kind(&self) -> &'static str {
        "param_read_reply"
    }
    fn fields(&self) -> Vec<Field> {
        vec![
            id_field(self.id),
            Field::new("status", Value::Int(self.status.into())),
            bytes_field("value", &self.value),
        ]
    }
}

/// Port 2 channel 2, both directions: `id u16, value`.
///
/// The Crazyflie echoes a successful write unchanged; for an unknown id it answers
/// `id u16, ENOENT`, which has the same layout as the echo of a one-byte write of the value 2,
/// so only the writer (who knows what it sent) can tell them apart. A write to a read-only
/// parameter gets no answer at all (crazyflie-firmware: param_logic.c `paramWriteProcess`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamWrite {
    /// parameter id
    pub id: u16,
    /// value bytes (little-endian, the TOC type's size)
    pub value: RawValue,
}

impl Command for ParamWrite {
    const PORT: u8 = port::PARAM;
    const CHANNEL: u8 = WRITE_CHANNEL;
    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u16(self.id).bytes(self.value.as_slice());
        finish(&w, Self::PORT, Self::CHANNEL)
    }
    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        const WHAT: &str = "param write";
        Self::check_port(packet, WHAT)?;
        let mut r = Reader::new(packet.data(), WHAT);
        let id = r.u16()?;
        let value = RawValue::read_rest(&mut r, WHAT)?;
        Ok(ParamWrite { id, value })
    }
}

impl Describe for ParamWrite {
    fn kind(&self) -> &'static str {
        "param_write"
    }
    fn fields(&self) -> Vec<Field> {
        vec![id_field(self.id), bytes_field("value", &self.value)]
    }
}

/// Why a misc message cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum NameError {
    /// the packet would exceed 30 data bytes
    #[error("{group}.{name} is too long for a set-by-name packet ({len} of 30 bytes)")]
    TooLong {
        /// group
        group: String,
        /// name
        name: String,
        /// bytes the packet would need
        len: usize,
    },
    /// a NUL inside a name
    #[error("parameter name contains a NUL byte")]
    Nul,
    /// a set-by-name without value bytes (it would read as a reply)
    #[error("set-by-name needs at least one value byte")]
    EmptyValue,
}

fn check_names(group: &str, name: &str, tail: usize) -> Result<(), NameError> {
    if group.contains('\0') || name.contains('\0') {
        return Err(NameError::Nul);
    }
    // command byte, both names with their NULs, then what follows the names
    let len = 1 + group.len() + 1 + name.len() + 1 + tail;
    if len > MAX_DATA {
        return Err(NameError::TooLong {
            group: group.to_owned(),
            name: name.to_owned(),
            len,
        });
    }
    Ok(())
}

/// SET_BY_NAME request body: `group\0 name\0 type value`. Built only through [`SetByName::new`]
/// or [`SetByName::raw`], so it always fits one packet.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct SetByName {
    group: String,
    name: String,
    type_byte: u8,
    value: RawValue,
}

impl SetByName {
    /// Set `group.name` to `value`, typed by the value's kind (as cflib's `set_value_raw`).
    pub fn new(group: &str, name: &str, value: ParamValue) -> Result<SetByName, NameError> {
        SetByName::raw(group, name, value.kind().code(), value.to_raw())
    }

    /// Any type byte and 1..=8 value bytes (for testing the firmware's checks).
    pub fn raw(
        group: &str,
        name: &str,
        type_byte: u8,
        value: RawValue,
    ) -> Result<SetByName, NameError> {
        if value.is_empty() {
            return Err(NameError::EmptyValue);
        }
        check_names(group, name, 1 + value.len())?;
        Ok(SetByName {
            group: group.to_owned(),
            name: name.to_owned(),
            type_byte,
            value,
        })
    }

    /// Group.
    pub fn group(&self) -> &str {
        &self.group
    }
    /// Name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Type byte sent.
    pub fn type_byte(&self) -> u8 {
        self.type_byte
    }
    /// Value bytes sent.
    pub fn value(&self) -> &RawValue {
        &self.value
    }
}

/// SET_BY_NAME reply body: `group\0 name\0 errno`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct SetByNameReply {
    group: String,
    name: String,
    errno: u8,
}

impl SetByNameReply {
    /// A reply; fails if the names do not fit.
    pub fn new(group: &str, name: &str, errno: u8) -> Result<SetByNameReply, NameError> {
        check_names(group, name, 1)?;
        Ok(SetByNameReply {
            group: group.to_owned(),
            name: name.to_owned(),
            errno,
        })
    }
    /// Group.
    pub fn group(&self) -> &str {
        &self.group
    }
    /// Name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// 0 on success, else ENOENT, EINVAL or EACCES.
    pub fn errno(&self) -> u8 {
        self.errno
    }
}

/// Port 2 channel 3: the miscellaneous commands, both directions. Requests and replies are
/// told apart by length (a SET_BY_NAME request carries type and value, its reply one errno
/// byte; V2 queries are 3 bytes, their replies 4 or more).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum ParamMisc {
    /// `00 group\0 name\0 type value`
    SetByName(SetByName),
    /// `00 group\0 name\0 errno`
    SetByNameReply(SetByNameReply),
    /// `01, id u16, value` (Crazyflie to host), sent when on-board code sets a parameter.
    ///
    /// The layout is the intent; the firmware read for this crate fills it unreliably
    /// (crazyflie-firmware: param_logic.c `paramSetInt`, `paramSetFloat`): the value is
    /// copied from offset 2, over the id's high byte, or, in newer `paramSetInt`, not copied
    /// at all. Treat the message as "parameter `id` probably changed, re-read it".
    ValueUpdated {
        /// parameter id
        id: u16,
        /// value bytes as sent
        value: RawValue,
    },
    /// `07, id u16`
    GetExtendedType {
        /// parameter id
        id: u16,
    },
    /// `07, id u16, 00, ext` or `07, id u16, errno` (ENOENT: unknown or not extended)
    ExtendedTypeReply {
        /// parameter id
        id: u16,
        /// the extended type (bit 0: persistent), or the errno
        result: Result<u8, u8>,
    },
    /// `08, id u16`
    GetDefaultValue {
        /// parameter id
        id: u16,
    },
    /// `08, id u16, 00, value` or `08, id u16, errno` (ENOENT: unknown or read-only)
    DefaultValueReply {
        /// parameter id
        id: u16,
        /// the default value bytes, or the errno
        result: Result<RawValue, u8>,
    },
}

impl Command for ParamMisc {
    const PORT: u8 = port::PARAM;
    const CHANNEL: u8 = MISC_CHANNEL;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        match self {
            ParamMisc::SetByName(s) => {
                w.u8(MISC_SET_BY_NAME)
                    .cstr(&s.group)
                    .cstr(&s.name)
                    .u8(s.type_byte)
                    .bytes(s.value.as_slice());
            }
            ParamMisc::SetByNameReply(s) => {
                w.u8(MISC_SET_BY_NAME)
                    .cstr(&s.group)
                    .cstr(&s.name)
                    .u8(s.errno);
            }
            ParamMisc::ValueUpdated { id, value } => {
                w.u8(MISC_VALUE_UPDATED).u16(*id).bytes(value.as_slice());
            }
            ParamMisc::GetExtendedType { id } => {
                w.u8(MISC_GET_EXTENDED_TYPE_V2).u16(*id);
            }
            ParamMisc::ExtendedTypeReply { id, result } => {
                w.u8(MISC_GET_EXTENDED_TYPE_V2).u16(*id);
                match result {
                    Ok(ext) => w.u8(0).u8(*ext),
                    Err(errno) => w.u8(*errno),
                };
            }
            ParamMisc::GetDefaultValue { id } => {
                w.u8(MISC_GET_DEFAULT_VALUE_V2).u16(*id);
            }
            ParamMisc::DefaultValueReply { id, result } => {
                w.u8(MISC_GET_DEFAULT_VALUE_V2).u16(*id);
                match result {
                    Ok(v) => w.u8(0).bytes(v.as_slice()),
                    Err(errno) => w.u8(*errno),
                };
            }
        }
        finish(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        const WHAT: &str = "param misc";
        Self::check_port(packet, WHAT)?;
        let mut r = Reader::new(packet.data(), WHAT);
        let msg = match r.u8()? {
            MISC_SET_BY_NAME => {
                let offset = r.offset();
                let group = r.cstr()?;
                let name = r.cstr()?;
                let bad = |_| DecodeError::Invalid {
                    what: WHAT,
                    offset,
                    reason: "name too long",
                };
                if r.remaining().len() == 1 {
                    ParamMisc::SetByNameReply(
                        SetByNameReply::new(&group, &name, r.u8()?).map_err(bad)?,
                    )
                } else {
                    let type_byte = r.u8()?;
                    let value = RawValue::read_rest(&mut r, WHAT)?;
                    ParamMisc::SetByName(
                        SetByName::raw(&group, &name, type_byte, value).map_err(bad)?,
                    )
                }
            }
            MISC_VALUE_UPDATED => {
                let id = r.u16()?;
                ParamMisc::ValueUpdated {
                    id,
                    value: RawValue::read_rest(&mut r, WHAT)?,
                }
            }
            cmd @ (MISC_GET_EXTENDED_TYPE_V2 | MISC_GET_DEFAULT_VALUE_V2) => {
                let id = r.u16()?;
                let ext = cmd == MISC_GET_EXTENDED_TYPE_V2;
                if r.remaining().is_empty() {
                    if ext {
                        ParamMisc::GetExtendedType { id }
                    } else {
                        ParamMisc::GetDefaultValue { id }
                    }
                } else {
                    let status = r.u8()?;
                    if ext {
                        let result = if status == 0 {
                            Ok(r.u8()?)
                        } else {
                            Err(status)
                        };
                        ParamMisc::ExtendedTypeReply { id, result }
                    } else {
                        let result = if status == 0 {
                            Ok(RawValue::read_rest(&mut r, WHAT)?)
                        } else {
                            Err(status)
                        };
                        ParamMisc::DefaultValueReply { id, result }
                    }
                }
            }
            byte => {
                return Err(DecodeError::UnknownType {
                    port: Self::PORT,
                    channel: Self::CHANNEL,
                    byte,
                });
            }
        };
        r.finish()?;
        Ok(msg)
    }
}

impl Describe for ParamMisc {
    fn kind(&self) -> &'static str {
        match self {
            ParamMisc::SetByName(_) => "param_set_by_name",
            ParamMisc::SetByNameReply(_) => "param_set_by_name_reply",
            ParamMisc::ValueUpdated { .. } => "param_value_updated",
            ParamMisc::GetExtendedType { .. } => "param_get_extended_type",
            ParamMisc::ExtendedTypeReply { .. } => "param_extended_type_reply",
            ParamMisc::GetDefaultValue { .. } => "param_get_default_value",
            ParamMisc::DefaultValueReply { .. } => "param_default_value_reply",
        }
    }

    fn fields(&self) -> Vec<Field> {
        let status =
            |r: Result<(), u8>| Field::new("status", Value::Int(r.err().unwrap_or(0).into()));
        match self {
            ParamMisc::SetByName(s) => vec![
                Field::new("group", Value::Text(s.group.clone())),
                Field::new("name", Value::Text(s.name.clone())),
                Field::new("type", Value::Int(s.type_byte.into())),
                bytes_field("value", &s.value),
            ],
            ParamMisc::SetByNameReply(s) => vec![
                Field::new("group", Value::Text(s.group.clone())),
                Field::new("name", Value::Text(s.name.clone())),
                Field::new("errno", Value::Int(s.errno.into())),
            ],
            ParamMisc::ValueUpdated { id, value } => {
                vec![id_field(*id), bytes_field("value", value)]
            }
            ParamMisc::GetExtendedType { id } | ParamMisc::GetDefaultValue { id } => {
                vec![id_field(*id)]
            }
            ParamMisc::ExtendedTypeReply { id, result } => {
                let mut f = vec![id_field(*id), status(result.map(|_| ()))];
                if let Ok(ext) = result {
                    f.push(Field::new("extended_type", Value::Int((*ext).into())));
                }
                f
            }
            ParamMisc::DefaultValueReply { id, result } => {
                let mut f = vec![id_field(*id), status(result.map(|_| ()))];
                if let Ok(v) = result {
                    f.push(bytes_field("value", v));
                }
                f
            }
        }
    }
}

/// Decode a port-2 packet sent by the host (TOC request, read, write or misc), for display.
pub fn decode_request(packet: &Packet) -> Result<Box<dyn Describe>, DecodeError> {
    Ok(match packet.channel() {
        0 => Box::new(ParamTocRequest::decode(packet)?),
        READ_CHANNEL => Box::new(ParamReadRequest::decode(packet)?),
        WRITE_CHANNEL => Box::new(ParamWrite::decode(packet)?),
        _ => Box::new(ParamMisc::decode(packet)?),
    })
}

/// Decode a port-2 packet sent by the Crazyflie, for display.
pub fn decode_reply(packet: &Packet) -> Result<Box<dyn Describe>, DecodeError> {
    Ok(match packet.channel() {
        0 => Box::new(ParamTocReply::decode(packet)?),
        READ_CHANNEL => Box::new(ParamReadReply::decode(packet)?),
        WRITE_CHANNEL => Box::new(ParamWrite::decode(packet)?),
        _ => Box::new(ParamMisc::decode(packet)?),
    })
}

/// A parameter by `group.name` or by id.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum ParamRef {
    /// `group.name`
    Name(String),
    /// TOC id
    Id(u16),
}

impl From<&str> for ParamRef {
    fn from(s: &str) -> Self {
        ParamRef::Name(s.to_owned())
    }
}

impl From<String> for ParamRef {
    fn from(s: String) -> Self {
        ParamRef::Name(s)
    }
}

impl From<u16> for ParamRef {
    fn from(id: u16) -> Self {
        ParamRef::Id(id)
    }
}

/// Why a parameter request was refused or failed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ParamError {
    /// the TOC has not been downloaded yet
    #[error("parameter TOC not downloaded yet")]
    TocNotReady,
    /// no such `group.name` in the TOC
    #[error("no parameter named {0} in the TOC")]
    UnknownName(String),
    /// no such id in the TOC
    #[error("no parameter with id {0} in the TOC")]
    UnknownId(u16),
    /// write to a read-only parameter (the firmware would silently ignore it)
    #[error("parameter {0} is read-only")]
    ReadOnly(String),
    /// write of a value of another type than the TOC's
    #[error("parameter {name} is {expected}, not {got}")]
    TypeMismatch {
        /// parameter
        name: String,
        /// type in the TOC
        expected: ParamKind,
        /// type of the value given
        got: ParamKind,
    },
    /// the TOC type byte names no known value kind
    #[error("parameter {name} has unsupported type byte 0x{type_byte:02x}")]
    UnsupportedType {
        /// parameter
        name: String,
        /// raw type byte
        type_byte: u8,
    },
    /// names too long for one packet
    #[error(transparent)]
    Name(#[from] NameError),
    /// the Crazyflie answered with an errno
    #[error("Crazyflie refused {name}: errno {errno} ({meaning})")]
    Remote {
        /// parameter
        name: String,
        /// errno from the reply
        errno: u8,
        /// what the errno means here
        meaning: &'static str,
    },
    /// no reply after all retries
    #[error("no reply for parameter {name} after {retries} retries")]
    Timeout {
        /// parameter
        name: String,
        /// resends made
        retries: u32,
    },
    /// a reply that cannot be right (wrong value size, echo differing from the request)
    #[error("bad reply for parameter {name}: {reason}")]
    BadReply {
        /// parameter
        name: String,
        /// what was wrong
        reason: String,
    },
}

/// Handle of one request, unique within a [`ParamClient`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RequestId(pub u32);

/// What a [`ParamClient`] reports.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamEvent {
    /// the TOC is known; requests by name work from now on
    TocReady {
        /// number of parameters
        count: usize,
        /// true if no item was downloaded
        from_cache: bool,
    },
    /// the TOC download failed; call `connect` again to retry
    TocFailed(TocError),
    /// a read finished
    Read {
        /// request handle
        request: RequestId,
        /// parameter id
        id: u16,
        /// `group.name`
        name: String,
        /// value read
        value: ParamValue,
    },
    /// a write was acknowledged by its echo
    Written {
        /// request handle
        request: RequestId,
        /// parameter id
        id: u16,
        /// `group.name`
        name: String,
        /// value written
        value: ParamValue,
    },
    /// a SET_BY_NAME succeeded
    SetByName {
        /// request handle
        request: RequestId,
        /// `group.name`
        name: String,
    },
    /// extended type answer
    ExtendedType {
        /// request handle
        request: RequestId,
        /// parameter id
        id: u16,
        /// `group.name`
        name: String,
        /// extended type bits (bit 0: persistent)
        extended_type: u8,
    },
    /// default value answer
    DefaultValue {
        /// request handle
        request: RequestId,
        /// parameter id
        id: u16,
        /// `group.name`
        name: String,
        /// firmware default
        value: ParamValue,
    },
    /// the Crazyflie announced a change; `value` is decoded only if its size fits the TOC
    /// type (see [`ParamMisc::ValueUpdated`])
    ValueUpdated {
        /// parameter id
        id: u16,
        /// `group.name`, if the TOC knows the id
        name: Option<String>,
        /// decoded value, if plausible
        value: Option<ParamValue>,
    },
    /// a request failed
    Failed {
        /// request handle
        request: RequestId,
        /// what went wrong
        error: ParamError,
    },
}

/// Settings of a [`ParamClient`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ParamClientConfig {
    /// TOC download settings
    pub toc: TocFetcherConfig,
    /// timeouts and retries of read, write and misc requests
    pub retry: RetryPolicy,
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Key {
    Read(u16),
    Write(u16),
    SetByName(String, String),
    ExtendedType(u16),
    Default(u16),
}

#[derive(Debug, Clone)]
struct Pending {
    request: RequestId,
    key: Key,
    packet: Packet,
    name: String,
    kind: Option<ParamKind>,
    sent: Option<(Timestamp, u32)>,
}

/// The parameter client of one Crazyflie.
///
/// Call [`connect`](Self::connect) once the link is up (it downloads or loads the TOC), feed
/// every port-2 packet to [`handle`](Self::handle), call [`poll`](Self::poll) at the
/// deadline, and drain [`poll_event`](Self::poll_event). At most one request per parameter
/// and operation is in flight; later ones wait their turn, so replies match unambiguously.
#[derive(Debug, Clone)]
pub struct ParamClient {
    config: ParamClientConfig,
    fetcher: TocFetcher,
    toc: Option<Toc>,
    pending: Vec<Pending>,
    events: VecDeque<ParamEvent>,
    values: HashMap<u16, ParamValue>,
    next_request: u32,
}

impl ParamClient {
    /// A client with no TOC yet.
    pub fn new(config: ParamClientConfig) -> ParamClient {
        ParamClient {
            config,
            fetcher: TocFetcher::new(port::PARAM, false, config.toc),
            toc: None,
            pending: Vec::new(),
            events: VecDeque::new(),
            values: HashMap::new(),
            next_request: 0,
        }
    }

    /// Start over on a (new) connection: forgets the TOC, values and pending requests, and
    /// starts the TOC download.
    pub fn connect(&mut self, now: Timestamp) -> Step {
        self.toc = None;
        self.pending.clear();
        self.values.clear();
        self.fetcher.start(now)
    }

    /// The TOC, once known.
    pub fn toc(&self) -> Option<&Toc> {
        self.toc.as_ref()
    }

    /// Use a TOC known by other means (skips the download). The firmware still needs one
    /// GET_INFO_V2 before it accepts 16-bit ids on old firmware; prefer [`connect`](Self::connect).
    pub fn set_toc(&mut self, toc: Toc) {
        self.toc = Some(toc);
    }

    /// Last value read, written or announced for `name`.
    pub fn value(&self, name: &str) -> Option<ParamValue> {
        let id = self.toc.as_ref()?.id_of(name)?;
        self.values.get(&id).copied()
    }

    /// Next event, oldest first.
    pub fn poll_event(&mut self) -> Option<ParamEvent> {
        self.events.pop_front()
    }

    /// Earliest deadline of anything in flight.
    pub fn deadline(&self) -> Option<Timestamp> {
        let timeout = self.config.retry.timeout;
        let pend = self
            .pending
            .iter()
            .filter_map(|p| p.sent.map(|(t, _)| t + timeout))
            .min();
        match (pend, self.fetcher.deadline()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    fn resolve(&self, param: &ParamRef) -> Result<(u16, String, ParamType), ParamError> {
        let toc = self.toc.as_ref().ok_or(ParamError::TocNotReady)?;
        let item = match param {
            ParamRef::Name(n) => toc
                .find(n)
                .ok_or_else(|| ParamError::UnknownName(n.clone()))?,
            ParamRef::Id(id) => toc.get(*id).ok_or(ParamError::UnknownId(*id))?,
        };
        Ok((item.id(), item.full_name(), ParamType(item.type_byte())))
    }

    fn kind_of(name: &str, ty: ParamType) -> Result<ParamKind, ParamError> {
        ty.kind().ok_or_else(|| ParamError::UnsupportedType {
            name: name.to_owned(),
            type_byte: ty.0,
        })
    }

    /// Read a parameter.
    pub fn read(
        &mut self,
        param: impl Into<ParamRef>,
        now: Timestamp,
    ) -> Result<(RequestId, Step), ParamError> {
        let (id, name, ty) = self.resolve(&param.into())?;
        let kind = Self::kind_of(&name, ty)?;
        let packet = ParamReadRequest { id }.encode();
        Ok(self.submit(Key::Read(id), packet, name, Some(kind), now))
    }

    /// Write a parameter; refuses read-only parameters and values of another type locally.
    pub fn write(
        &mut self,
        param: impl Into<ParamRef>,
        value: ParamValue,
        now: Timestamp,
    ) -> Result<(RequestId, Step), ParamError> {
        let (id, name, ty) = self.resolve(&param.into())?;
        let kind = Self::kind_of(&name, ty)?;
        if ty.is_read_only() {
            return Err(ParamError::ReadOnly(name));
        }
        if value.kind() != kind {
            return Err(ParamError::TypeMismatch {
                name,
                expected: kind,
                got: value.kind(),
            });
        }
        let packet = ParamWrite {
            id,
            value: value.to_raw(),
        }
        .encode();
        Ok(self.submit(Key::Write(id), packet, name, Some(kind), now))
    }

    /// Set `group.name` by name (port 2 channel 3, SET_BY_NAME): needs no TOC; the
    /// Crazyflie checks name, type and access and answers with an errno.
    pub fn set_by_name(
        &mut self,
        group: &str,
        name: &str,
        value: ParamValue,
        now: Timestamp,
    ) -> Result<(RequestId, Step), ParamError> {
        let msg = SetByName::new(group, name, value)?;
        let packet = ParamMisc::SetByName(msg).encode();
        let key = Key::SetByName(group.to_owned(), name.to_owned());
        Ok(self.submit(
            key,
            packet,
            format!("{group}.{name}"),
            Some(value.kind()),
            now,
        ))
    }

    /// Ask for a parameter's extended type (CRTP protocol 11 and later).
    pub fn get_extended_type(
        &mut self,
        param: impl Into<ParamRef>,
        now: Timestamp,
    ) -> Result<(RequestId, Step), ParamError> {
        let (id, name, _) = self.resolve(&param.into())?;
        let packet = ParamMisc::GetExtendedType { id }.encode();
        Ok(self.submit(Key::ExtendedType(id), packet, name, None, now))
    }

    /// Ask for a parameter's firmware default value (CRTP protocol 11 and later).
    pub fn get_default_value(
        &mut self,
        param: impl Into<ParamRef>,
        now: Timestamp,
    ) -> Result<(RequestId, Step), ParamError> {
        let (id, name, ty) = self.resolve(&param.into())?;
        let kind = Self::kind_of(&name, ty)?;
        let packet = ParamMisc::GetDefaultValue { id }.encode();
        Ok(self.submit(Key::Default(id), packet, name, Some(kind), now))
    }

    fn submit(
        &mut self,
        key: Key,
        packet: Packet,
        name: String,
        kind: Option<ParamKind>,
        now: Timestamp,
    ) -> (RequestId, Step) {
        let request = RequestId(self.next_request);
        self.next_request = self.next_request.wrapping_add(1);
        let busy = self.pending.iter().any(|p| p.key == key);
        let sent = (!busy).then_some((now, 0));
        self.pending.push(Pending {
            request,
            key,
            packet,
            name,
            kind,
            sent,
        });
        let send = if busy { Vec::new() } else { vec![packet] };
        (
            request,
            Step {
                send,
                deadline: self.deadline(),
            },
        )
    }

    /// Remove the in-flight request for `key`, and send the next one queued behind it.
    fn complete(&mut self, key: &Key, now: Timestamp, send: &mut Vec<Packet>) -> Option<Pending> {
        let pos = self
            .pending
            .iter()
            .position(|p| &p.key == key && p.sent.is_some())?;
        let done = self.pending.remove(pos);
        if let Some(next) = self.pending.iter_mut().find(|p| &p.key == key) {
            next.sent = Some((now, 0));
            send.push(next.packet);
        }
        Some(done)
    }

    fn fail(&mut self, request: RequestId, error: ParamError) {
        self.events.push_back(ParamEvent::Failed { request, error });
    }

    fn remote(&mut self, done: &Pending, errno: u8) {
        let error = ParamError::Remote {
            name: done.name.clone(),
            errno,
            meaning: errno_meaning(errno),
        };
        self.fail(done.request, error);
    }

    /// Feed a packet from port 2 (others are ignored).
    pub fn handle(&mut self, packet: &Packet, now: Timestamp, cache: &mut dyn TocCache) -> Step {
        let mut send = Vec::new();
        if packet.port() == port::PARAM {
            match packet.channel() {
                0 => {
                    send = self.fetcher.handle(packet, now, cache).send;
                    self.check_fetcher();
                }
                READ_CHANNEL => {
                    if let Ok(reply) = ParamReadReply::decode(packet) {
                        self.on_read(reply, now, &mut send);
                    }
                }
                WRITE_CHANNEL => {
                    if let Ok(reply) = ParamWrite::decode(packet) {
                        self.on_write(reply, now, &mut send);
                    }
                }
                _ => {
                    if let Ok(msg) = ParamMisc::decode(packet) {
                        self.on_misc(msg, now, &mut send);
                    }
                }
            }
        }
        Step {
            send,
            deadline: self.deadline(),
        }
    }

    fn check_fetcher(&mut self) {
        match self.fetcher.take_outcome() {
            Some(Ok(outcome)) => {
                self.events.push_back(ParamEvent::TocReady {
                    count: outcome.toc.len(),
                    from_cache: outcome.from_cache,
                });
                self.toc = Some(outcome.toc);
            }
            Some(Err(e)) => self.events.push_back(ParamEvent::TocFailed(e)),
            None => {}
        }
    }

    fn decoded(done: &Pending, bytes: &[u8]) -> Result<ParamValue, ParamError> {
        let kind = done.kind.ok_or_else(|| ParamError::BadReply {
            name: done.name.clone(),
            reason: "no type known".into(),
        })?;
        ParamValue::decode(kind, bytes).map_err(|e| ParamError::BadReply {
            name: done.name.clone(),
            reason: e.to_string(),
        })
    }

    fn on_read(&mut self, reply: ParamReadReply, now: Timestamp, send: &mut Vec<Packet>) {
        let Some(done) = self.complete(&Key::Read(reply.id), now, send) else {
            return;
        };
        if reply.status != 0 {
            return self.remote(&done, reply.status);
        }
        match Self::decoded(&done, reply.value.as_slice()) {
            Ok(value) => {
                self.values.insert(reply.id, value);
                self.events.push_back(ParamEvent::Read {
                    request: done.request,
                    id: reply.id,
                    name: done.name,
                    value,
                });
            }
            Err(e) => self.fail(done.request, e),
        }
    }

    fn on_write(&mut self, reply: ParamWrite, now: Timestamp, send: &mut Vec<Packet>) {
        let Some(done) = self.complete(&Key::Write(reply.id), now, send) else {
            return;
        };
        // The echo carries exactly what was sent; anything else of one byte is the errno form.
        let sent = ParamWrite::decode(&done.packet).map(|w| w.value).ok();
        if sent == Some(reply.value) {
            match Self::decoded(&done, reply.value.as_slice()) {
                Ok(value) => {
                    self.values.insert(reply.id, value);
                    self.events.push_back(ParamEvent::Written {
                        request: done.request,
                        id: reply.id,
                        name: done.name,
                        value,
                    });
                }
                Err(e) => self.fail(done.request, e),
            }
        } else if let [errno] = reply.value.as_slice() {
            self.remote(&done, *errno);
        } else {
            let e = ParamError::BadReply {
                name: done.name.clone(),
                reason: "write echo differs from the value sent".into(),
            };
            self.fail(done.request, e);
        }
    }

    fn on_misc(&mut self, msg: ParamMisc, now: Timestamp, send: &mut Vec<Packet>) {
        match msg {
            ParamMisc::SetByNameReply(r) => {
                let key = Key::SetByName(r.group.clone(), r.name.clone());
                let Some(done) = self.complete(&key, now, send) else {
                    return;
                };
                if r.errno != 0 {
                    return self.remote(&done, r.errno);
                }
                if let (Some(toc), Ok(w)) = (self.toc.as_ref(), ParamMisc::decode(&done.packet)) {
                    if let (Some(item), ParamMisc::SetByName(s)) = (toc.find(&done.name), w) {
                        if let Some(v) = ParamType(item.type_byte())
                            .kind()
                            .and_then(|k| ParamValue::decode(k, s.value.as_slice()).ok())
                        {
                            self.values.insert(item.id(), v);
                        }
                    }
                }
                self.events.push_back(ParamEvent::SetByName {
                    request: done.request,
                    name: done.name,
                });
            }
            ParamMisc::ValueUpdated { id, value } => {
                let item = self.toc.as_ref().and_then(|t| t.get(id));
                let name = item.map(|i| i.full_name());
                let decoded = item
                    .and_then(|i| ParamType(i.type_byte()).kind())
                    .and_then(|k| ParamValue::decode(k, value.as_slice()).ok());
                match decoded {
                    Some(v) => {
                        self.values.insert(id, v);
                    }
                    None => {
                        self.values.remove(&id);
                    }
                }
                self.events.push_back(ParamEvent::ValueUpdated {
                    id,
                    name,
                    value: decoded,
                });
            }
            ParamMisc::ExtendedTypeReply { id, result } => {
                let Some(done) = self.complete(&Key::ExtendedType(id), now, send) else {
                    return;
                };
                match result {
                    Ok(extended_type) => self.events.push_back(ParamEvent::ExtendedType {
                        request: done.request,
                        id,
                        name: done.name,
                        extended_type,
                    }),
                    Err(errno) => self.remote(&done, errno),
                }
            }
            ParamMisc::DefaultValueReply { id, result } => {
                let Some(done) = self.complete(&Key::Default(id), now, send) else {
                    return;
                };
                match result.map(|v| Self::decoded(&done, v.as_slice())) {
                    Ok(Ok(value)) => self.events.push_back(ParamEvent::DefaultValue {
                        request: done.request,
                        id,
                        name: done.name,
                        value,
                    }),
                    Ok(Err(e)) => self.fail(done.request, e),
                    Err(errno) => self.remote(&done, errno),
                }
            }
            // Requests never come from the Crazyflie.
            ParamMisc::SetByName(_)
            | ParamMisc::GetExtendedType { .. }
            | ParamMisc::GetDefaultValue { .. } => {}
        }
    }

    /// Resend what timed out, fail what used up its retries.
    pub fn poll(&mut self, now: Timestamp) -> Step {
        let mut send = self.fetcher.poll(now).send;
        self.check_fetcher();
        let RetryPolicy {
            timeout,
            max_retries,
        } = self.config.retry;
        let mut expired = Vec::new();
        for p in self.pending.iter_mut() {
            if let Some((t, retries)) = p.sent {
                if t + timeout <= now {
                    if retries >= max_retries {
                        expired.push(p.key.clone());
                    } else {
                        p.sent = Some((now, retries + 1));
                        send.push(p.packet);
                    }
                }
            }
        }
        for key in expired {
            if let Some(done) = self.complete(&key, now, &mut send) {
                let retries = done.sent.map_or(0, |(_, r)| r);
                let error = ParamError::Timeout {
                    name: done.name.clone(),
                    retries,
                };
                self.fail(done.request, error);
            }
        }
        Step {
            send,
            deadline: self.deadline(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::toc::testing::FakeTocServer;
    use crate::toc::{MemoryTocCache, NoTocCache, TocItem};
    use crate::toc::{TocReply, TocRequest};
    use proptest::prelude::*;
    use std::time::Duration;

    #[test]
    fn vector_31_set_by_name() {
        let msg = ParamMisc::SetByName(
            SetByName::raw(
                "stabilizer",
                "estimator",
                0x08,
                RawValue::new(&[2]).unwrap(),
            )
            .unwrap(),
        );
        let expected = [
            0x2F, 0x00, 0x73, 0x74, 0x61, 0x62, 0x69, 0x6c, 0x69, 0x7a, 0x65, 0x72, 0x00, 0x65,
            0x73, 0x74, 0x69, 0x6d, 0x61, 0x74, 0x6f, 0x72, 0x00, 0x08, 0x02,
        ];
        assert_eq!(msg.encode().to_vec(), expected);
        // Same bytes through the typed constructor.
        let typed = SetByName::new("stabilizer", "estimator", ParamValue::U8(2)).unwrap();
        assert_eq!(ParamMisc::SetByName(typed).encode().to_vec(), expected);
        assert_eq!(ParamMisc::decode(&msg.encode()).unwrap(), msg);
    }

    #[test]
    fn vector_31_through_the_client() {
        let mut c = ParamClient::new(ParamClientConfig::default());
        let (_, step) = c
            .set_by_name(
                "stabilizer",
                "estimator",
                ParamValue::U8(2),
                Timestamp::ZERO,
            )
            .unwrap();
        let bytes: Vec<_> = step.send.iter().map(Packet::to_vec).collect();
        assert_eq!(
            bytes,
            [vec![
                0x2F, 0x00, 0x73, 0x74, 0x61, 0x62, 0x69, 0x6c, 0x69, 0x7a, 0x65, 0x72, 0x00, 0x65,
                0x73, 0x74, 0x69, 0x6d, 0x61, 0x74, 0x6f, 0x72, 0x00, 0x08, 0x02,
            ]]
        );
    }

    #[test]
    fn golden_layouts() {
        assert_eq!(
            ParamReadRequest { id: 0x0102 }.encode().to_vec(),
            [0x2D, 0x02, 0x01]
        );
        let ok = ParamReadReply {
            id: 0x0102,
            status: 0,
            value: ParamValue::F32(1.0).to_raw(),
        };
        assert_eq!(
            ok.encode().to_vec(),
            [0x2D, 0x02, 0x01, 0x00, 0x00, 0x00, 0x80, 0x3f]
        );
        let enoent = ParamReadReply {
            id: 0x0102,
            status: ENOENT,
            value: RawValue::default(),
        };
        assert_eq!(enoent.encode().to_vec(), [0x2D, 0x02, 0x01, 0x02]);
        let w = ParamWrite {
            id: 7,
            value: ParamValue::U16(0xBEEF).to_raw(),
        };
        assert_eq!(w.encode().to_vec(), [0x2E, 0x07, 0x00, 0xEF, 0xBE]);
        let upd = ParamMisc::ValueUpdated {
            id: 0x0203,
            value: ParamValue::I8(-1).to_raw(),
        };
        assert_eq!(upd.encode().to_vec(), [0x2F, 0x01, 0x03, 0x02, 0xFF]);
        let reply = ParamMisc::SetByNameReply(SetByNameReply::new("a", "b", EACCES).unwrap());
        assert_eq!(reply.encode().to_vec(), [0x2F, 0x00, b'a', 0, b'b', 0, 13]);
        assert_eq!(
            ParamMisc::GetExtendedType { id: 5 }.encode().to_vec(),
            [0x2F, 0x07, 0x05, 0x00]
        );
        // crazyflie-firmware: test/modules/src/test_param_logic.c, V2 layouts.
        assert_eq!(
            ParamMisc::ExtendedTypeReply {
                id: 5,
                result: Ok(1)
            }
            .encode()
            .to_vec(),
            [0x2F, 0x07, 0x05, 0x00, 0x00, 0x01]
        );
        assert_eq!(
            ParamMisc::ExtendedTypeReply {
                id: 0xFFFF,
                result: Err(ENOENT)
            }
            .encode()
            .to_vec(),
            [0x2F, 0x07, 0xFF, 0xFF, 0x02]
        );
        assert_eq!(
            ParamMisc::GetDefaultValue { id: 5 }.encode().to_vec(),
            [0x2F, 0x08, 0x05, 0x00]
        );
        assert_eq!(
            ParamMisc::DefaultValueReply {
                id: 5,
                result: Ok(ParamValue::U16(0).to_raw())
            }
            .encode()
            .to_vec(),
            [0x2F, 0x08, 0x05, 0x00, 0x00, 0x00, 0x00]
        );
        assert_eq!(
            ParamTocRequest(TocRequest::GetItem { id: 1 })
                .encode()
                .to_vec(),
            [0x2C, 0x02, 0x01, 0x00]
        );
    }

    #[test]
    fn type_byte_bits() {
        let t = ParamType(0x08 | 0x20 | 0x40);
        assert_eq!(t.kind(), Some(ParamKind::U8));
        assert!(t.is_core() && t.is_read_only() && t.is_unsigned());
        assert!(!t.is_float() && !t.is_extended());
        assert_eq!(ParamType(0x06).size(), 4);
        assert!(ParamType(0x06).is_float());
        assert_eq!(ParamType(0x07).size(), 8);
        assert_eq!(ParamType(0x05).kind(), Some(ParamKind::F16));
        assert_eq!(ParamType(0x04).kind(), None);
        assert_eq!(ParamType(0x0E).kind(), None);
        assert!(ParamType(0x16).is_extended());
        for code in 0..16 {
            if let Some(k) = ParamKind::from_code(code) {
                assert_eq!(k.code(), code);
                assert_eq!(k.size(), ParamType(code).size());
            }
        }
    }

    #[test]
    fn value_encoding() {
        assert_eq!(ParamValue::I16(-2).to_raw().as_slice(), [0xFE, 0xFF]);
        assert_eq!(
            ParamValue::U64(0x0102030405060708).to_raw().as_slice(),
            [8, 7, 6, 5, 4, 3, 2, 1]
        );
        assert_eq!(
            ParamValue::F64(1.0).to_raw().as_slice(),
            [0, 0, 0, 0, 0, 0, 0xF0, 0x3F]
        );
        assert_eq!(ParamValue::F16(0x3C00).as_f64(), 1.0);
        assert!(ParamValue::decode(ParamKind::U16, &[1]).is_err());
        assert!(ParamValue::decode(ParamKind::U16, &[1, 2, 3]).is_err());
        assert_eq!(
            ParamValue::from_f64(ParamKind::U8, 255.0),
            Some(ParamValue::U8(255))
        );
        assert_eq!(ParamValue::from_f64(ParamKind::U8, 256.0), None);
        assert_eq!(ParamValue::from_f64(ParamKind::I8, -1.5), None);
        assert_eq!(ParamValue::from_f64(ParamKind::I32, f64::NAN), None);
        assert_eq!(
            ParamValue::from_f64(ParamKind::F16, 1.0),
            Some(ParamValue::F16(0x3C00))
        );
        assert_eq!(ParamValue::U8(3).to_string(), "3");
    }

    #[test]
    fn misc_requests_and_replies_are_told_apart() {
        let req = ParamMisc::SetByName(SetByName::new("g", "n", ParamValue::U8(0)).unwrap());
        let rep = ParamMisc::SetByNameReply(SetByNameReply::new("g", "n", 0).unwrap());
        assert_eq!(ParamMisc::decode(&req.encode()).unwrap(), req);
        assert_eq!(ParamMisc::decode(&rep.encode()).unwrap(), rep);
        let too_long = SetByName::new(&"g".repeat(20), "n", ParamValue::U64(0));
        assert!(matches!(too_long, Err(NameError::TooLong { len: 33, .. })));
        // Success of extended type without the type byte is malformed.
        let p = Packet::new(2, 3, &[7, 0, 0, 0]).unwrap();
        assert!(ParamMisc::decode(&p).is_err());
        assert!(ParamMisc::decode(&Packet::new(2, 3, &[9]).unwrap()).is_err());
        assert!(ParamMisc::decode(&Packet::new(2, 2, &[1, 0, 0]).unwrap()).is_err());
    }

    #[test]
    fn decode_by_direction() {
        let p = Packet::new(2, 1, &[1, 0]).unwrap();
        assert_eq!(decode_request(&p).unwrap().kind(), "param_read");
        assert!(decode_reply(&p).is_err(), "a read reply has a status byte");
        let p = ParamMisc::SetByNameReply(SetByNameReply::new("a", "b", 0).unwrap()).encode();
        assert_eq!(decode_reply(&p).unwrap().kind(), "param_set_by_name_reply");
        let p = ParamTocReply(TocReply::NoSuchItem).encode();
        assert_eq!(decode_reply(&p).unwrap().kind(), "param_toc_no_item");
        assert!(matches!(
            decode_request(&Packet::new(5, 1, &[1, 0]).unwrap()),
            Err(DecodeError::WrongPort { port: 5, .. })
        ));
    }

    #[test]
    fn describe_names_fields() {
        let m = ParamMisc::ExtendedTypeReply {
            id: 3,
            result: Ok(1),
        };
        assert_eq!(m.kind(), "param_extended_type_reply");
        let names: Vec<_> = m.fields().iter().map(|f| f.name).collect();
        assert_eq!(names, ["id", "status", "extended_type"]);
        assert_eq!(ParamReadRequest { id: 1 }.kind(), "param_read");
        assert_eq!(
            ParamWrite {
                id: 1,
                value: RawValue::default()
            }
            .fields()[0]
                .value,
            Value::Int(1)
        );
        let toc = ParamTocReply(TocReply::NoSuchItem);
        assert_eq!(toc.kind(), "param_toc_no_item");
    }

    // --- A fake Crazyflie parameter subsystem, answering per param_logic.c ---

    struct FakeParam {
        group: &'static str,
        name: &'static str,
        type_byte: u8,
        value: Vec<u8>,
        default: Vec<u8>,
        extended_type: u8,
    }

    struct FakeCf {
        toc: FakeTocServer,
        params: Vec<FakeParam>,
        /// drop the next n replies on channels 1-3
        drop_next: usize,
        silent: bool,
    }

    impl FakeCf {
        fn new() -> FakeCf {
            let p = |group, name, type_byte, value: &[u8]| FakeParam {
                group,
                name,
                type_byte,
                value: value.to_vec(),
                default: value.to_vec(),
                extended_type: 0,
            };
            let mut params = vec![
                p("stabilizer", "estimator", 0x08 | 0x20, &[2]),
                p("pid_rate", "roll_kp", 0x06, &250.0f32.to_le_bytes()),
                p("deck", "bcFlow2", 0x08 | 0x40 | 0x20, &[1]),
                p("ring", "effect", 0x08, &[6]),
                p("kalman", "big", 0x0B, &7u64.to_le_bytes()),
                p("pm", "lowVoltage", 0x06 | 0x10, &3.2f32.to_le_bytes()),
            ];
            params[5].extended_type = 1;
            let items = params
                .iter()
                .enumerate()
                .map(|(i, p)| TocItem::new(i as u16, p.type_byte, p.group, p.name).unwrap())
                .collect();
            FakeCf {
                toc: FakeTocServer::new(2, items, 0xC0FFEE),
                params,
                drop_next: 0,
                silent: false,
            }
        }

        fn answer(&mut self, req: &Packet) -> Option<Packet> {
            if self.silent {
                return None;
            }
            if req.channel() == 0 {
                return self.toc.answer(req);
            }
            let reply = self.answer_param(req)?;
            if self.drop_next > 0 {
                self.drop_next -= 1;
                return None;
            }
            Some(reply)
        }

        fn answer_param(&mut self, req: &Packet) -> Option<Packet> {
            let raw = |b: &[u8]| RawValue::new(b).unwrap();
            match req.channel() {
                READ_CHANNEL => {
                    let r = ParamReadRequest::decode(req).ok()?;
                    Some(
                        match self.params.get(r.id as usize) {
                            Some(p) => ParamReadReply {
                                id: r.id,
                                status: 0,
                                value: raw(&p.value),
                            },
                            None => ParamReadReply {
                                id: r.id,
                                status: ENOENT,
                                value: RawValue::default(),
                            },
                        }
                        .encode(),
                    )
                }
                WRITE_CHANNEL => {
                    let w = ParamWrite::decode(req).ok()?;
                    let Some(p) = self.params.get_mut(w.id as usize) else {
                        return Some(
                            ParamWrite {
                                id: w.id,
                                value: raw(&[ENOENT]),
                            }
                            .encode(),
                        );
                    };
                    if p.type_byte & 0x40 != 0 {
                        return None;
                    }
                    let n = ParamType(p.type_byte).size();
                    p.value = w.value.as_slice().get(..n)?.to_vec();
                    Some(*req)
                }
                _ => match ParamMisc::decode(req).ok()? {
                    ParamMisc::SetByName(s) => {
                        let found = self
                            .params
                            .iter_mut()
                            .find(|p| p.group == s.group() && p.name == s.name());
                        let errno = match found {
                            None => ENOENT,
                            Some(p) if s.type_byte() != p.type_byte & !(0x20 | 0x40 | 0x10) => {
                                EINVAL
                            }
                            Some(p) if p.type_byte & 0x40 != 0 => EACCES,
                            Some(p) => {
                                p.value = s.value().as_slice().to_vec();
                                0
                            }
                        };
                        Some(
                            ParamMisc::SetByNameReply(
                                SetByNameReply::new(s.group(), s.name(), errno).unwrap(),
                            )
                            .encode(),
                        )
                    }
                    ParamMisc::GetExtendedType { id } => {
                        let result = match self.params.get(id as usize) {
                            Some(p) if p.type_byte & 0x10 != 0 => Ok(p.extended_type),
                            _ => Err(ENOENT),
                        };
                        Some(ParamMisc::ExtendedTypeReply { id, result }.encode())
                    }
                    ParamMisc::GetDefaultValue { id } => {
                        let result = match self.params.get(id as usize) {
                            Some(p) if p.type_byte & 0x40 == 0 => Ok(raw(&p.default)),
                            _ => Err(ENOENT),
                        };
                        Some(ParamMisc::DefaultValueReply { id, result }.encode())
                    }
                    _ => None,
                },
            }
        }
    }

    /// Deliver `step` and every follow-up until the link is quiet; returns packets sent.
    fn pump(
        client: &mut ParamClient,
        cf: &mut FakeCf,
        step: Step,
        now: Timestamp,
        cache: &mut dyn TocCache,
    ) -> usize {
        let mut queue: VecDeque<Packet> = step.send.into();
        let mut sent = 0;
        while let Some(p) = queue.pop_front() {
            sent += 1;
            if let Some(reply) = cf.answer(&p) {
                queue.extend(client.handle(&reply, now, cache).send);
            }
        }
        sent
    }

    /// Run until nothing is pending, stepping virtual time from deadline to deadline.
    fn settle(client: &mut ParamClient, cf: &mut FakeCf, mut now: Timestamp) -> Timestamp {
        for _ in 0..1000 {
            let Some(d) = client.deadline() else {
                return now;
            };
            now = d.max(now);
            let step = client.poll(now);
            pump(client, cf, step, now, &mut NoTocCache);
        }
        panic!("client never settled");
    }

    fn events(client: &mut ParamClient) -> Vec<ParamEvent> {
        std::iter::from_fn(|| client.poll_event()).collect()
    }

    fn connected(cf: &mut FakeCf) -> ParamClient {
        let mut c = ParamClient::new(ParamClientConfig::default());
        let step = c.connect(Timestamp::ZERO);
        pump(&mut c, cf, step, Timestamp::ZERO, &mut NoTocCache);
        assert_eq!(
            events(&mut c),
            [ParamEvent::TocReady {
                count: 6,
                from_cache: false
            }]
        );
        c
    }

    #[test]
    fn read_write_round_trip_against_fake() {
        let mut cf = FakeCf::new();
        let mut c = connected(&mut cf);
        let now = Timestamp::from_millis(5);

        let (r1, step) = c.read("pid_rate.roll_kp", now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(
            events(&mut c),
            [ParamEvent::Read {
                request: r1,
                id: 1,
                name: "pid_rate.roll_kp".into(),
                value: ParamValue::F32(250.0)
            }]
        );

        let (r2, step) = c.write("ring.effect", ParamValue::U8(2), now).unwrap();
        // Writing 2 to a u8 echoes `id, 02`: the same bytes as an ENOENT reply, which the
        // client must still read as success because it matches what it sent.
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(
            events(&mut c),
            [ParamEvent::Written {
                request: r2,
                id: 3,
                name: "ring.effect".into(),
                value: ParamValue::U8(2)
            }]
        );
        assert_eq!(cf.params[3].value, [2]);
        assert_eq!(c.value("ring.effect"), Some(ParamValue::U8(2)));

        let (_, step) = c.read(4u16, now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert!(matches!(
            events(&mut c).as_slice(),
            [ParamEvent::Read {
                value: ParamValue::U64(7),
                ..
            }]
        ));
        assert_eq!(c.deadline(), None, "nothing left in flight");
    }

    #[test]
    fn local_refusals() {
        let mut cf = FakeCf::new();
        let mut c = ParamClient::new(ParamClientConfig::default());
        let now = Timestamp::ZERO;
        assert_eq!(
            c.read("ring.effect", now).unwrap_err(),
            ParamError::TocNotReady
        );
        let step = c.connect(now);
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(
            c.write("deck.bcFlow2", ParamValue::U8(0), now).unwrap_err(),
            ParamError::ReadOnly("deck.bcFlow2".into())
        );
        let err = c
            .write("pid_rate.roll_kp", ParamValue::U8(1), now)
            .unwrap_err();
        assert_eq!(
            err,
            ParamError::TypeMismatch {
                name: "pid_rate.roll_kp".into(),
                expected: ParamKind::F32,
                got: ParamKind::U8
            }
        );
        assert_eq!(
            err.to_string(),
            "parameter pid_rate.roll_kp is float, not uint8_t"
        );
        assert_eq!(
            c.read("nope.nope", now).unwrap_err(),
            ParamError::UnknownName("nope.nope".into())
        );
        assert_eq!(c.read(99u16, now).unwrap_err(), ParamError::UnknownId(99));
    }

    #[test]
    fn set_by_name_without_toc_and_remote_errors() {
        let mut cf = FakeCf::new();
        let mut c = ParamClient::new(ParamClientConfig::default());
        let now = Timestamp::ZERO;
        let (r, step) = c
            .set_by_name("stabilizer", "estimator", ParamValue::U8(1), now)
            .unwrap();
        assert_eq!(step.send.len(), 1);
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(
            events(&mut c),
            [ParamEvent::SetByName {
                request: r,
                name: "stabilizer.estimator".into()
            }]
        );
        assert_eq!(cf.params[0].value, [1]);

        for (group, name, value, errno) in [
            ("no", "such", ParamValue::U8(1), ENOENT),
            ("pid_rate", "roll_kp", ParamValue::U8(1), EINVAL),
            ("deck", "bcFlow2", ParamValue::U8(0), EACCES),
        ] {
            let (r, step) = c.set_by_name(group, name, value, now).unwrap();
            pump(&mut c, &mut cf, step, now, &mut NoTocCache);
            let ev = events(&mut c);
            let [
                ParamEvent::Failed {
                    request,
                    error: ParamError::Remote { errno: e, .. },
                },
            ] = ev.as_slice()
            else {
                panic!("expected a remote error, got {ev:?}");
            };
            assert_eq!((*request, *e), (r, errno));
        }
    }

    #[test]
    fn extended_type_and_default() {
        let mut cf = FakeCf::new();
        let mut c = connected(&mut cf);
        let now = Timestamp::ZERO;
        let (r, step) = c.get_extended_type("pm.lowVoltage", now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(
            events(&mut c),
            [ParamEvent::ExtendedType {
                request: r,
                id: 5,
                name: "pm.lowVoltage".into(),
                extended_type: 1
            }]
        );
        let (_, step) = c.get_extended_type("ring.effect", now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert!(matches!(
            events(&mut c).as_slice(),
            [ParamEvent::Failed {
                error: ParamError::Remote { errno: ENOENT, .. },
                ..
            }]
        ));
        let (_, step) = c.get_default_value("pid_rate.roll_kp", now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert!(matches!(
            events(&mut c).as_slice(),
            [ParamEvent::DefaultValue { value: ParamValue::F32(v), .. }] if *v == 250.0
        ));
    }

    #[test]
    fn timeouts_retry_then_fail() {
        let mut cf = FakeCf::new();
        let mut c = connected(&mut cf);
        let now = Timestamp::ZERO;
        // One reply lost: the resend after the timeout succeeds.
        cf.drop_next = 1;
        let (r, step) = c.read("ring.effect", now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert!(events(&mut c).is_empty());
        assert_eq!(c.deadline(), Some(now + Duration::from_millis(250)));
        let end = settle(&mut c, &mut cf, now);
        assert_eq!(end, Timestamp::from_millis(250));
        assert!(matches!(
            events(&mut c).as_slice(),
            [ParamEvent::Read { request, value: ParamValue::U8(6), .. }] if *request == r
        ));

        // A silent Crazyflie: 1 send + 5 retries, then a timeout naming the parameter.
        cf.silent = true;
        let (r, step) = c.read("ring.effect", end).unwrap();
        let mut sent = step.send.len();
        while let Some(d) = c.deadline() {
            sent += c.poll(d).send.len();
        }
        assert_eq!(sent, 6);
        let ev = events(&mut c);
        assert_eq!(
            ev,
            [ParamEvent::Failed {
                request: r,
                error: ParamError::Timeout {
                    name: "ring.effect".into(),
                    retries: 5
                }
            }]
        );
    }

    #[test]
    fn same_parameter_requests_queue() {
        let mut cf = FakeCf::new();
        let mut c = connected(&mut cf);
        let now = Timestamp::ZERO;
        let (a, s1) = c.write("ring.effect", ParamValue::U8(1), now).unwrap();
        let (b, s2) = c.write("ring.effect", ParamValue::U8(9), now).unwrap();
        assert_eq!(s1.send.len(), 1);
        assert!(s2.send.is_empty(), "second write waits for the first echo");
        pump(&mut c, &mut cf, s1, now, &mut NoTocCache);
        let ev = events(&mut c);
        assert!(matches!(ev.as_slice(), [
            ParamEvent::Written { request: x, value: ParamValue::U8(1), .. },
            ParamEvent::Written { request: y, value: ParamValue::U8(9), .. },
        ] if *x == a && *y == b));
        assert_eq!(cf.params[3].value, [9]);
    }

    #[test]
    fn value_updated_event() {
        let mut cf = FakeCf::new();
        let mut c = connected(&mut cf);
        let upd = ParamMisc::ValueUpdated {
            id: 3,
            value: ParamValue::U8(4).to_raw(),
        }
        .encode();
        c.handle(&upd, Timestamp::ZERO, &mut NoTocCache);
        assert_eq!(
            events(&mut c),
            [ParamEvent::ValueUpdated {
                id: 3,
                name: Some("ring.effect".into()),
                value: Some(ParamValue::U8(4))
            }]
        );
        assert_eq!(c.value("ring.effect"), Some(ParamValue::U8(4)));
        // Without value bytes (as some firmware sends it): name known, value unknown.
        let bare = ParamMisc::ValueUpdated {
            id: 3,
            value: RawValue::default(),
        }
        .encode();
        c.handle(&bare, Timestamp::ZERO, &mut NoTocCache);
        assert!(matches!(
            events(&mut c).as_slice(),
            [ParamEvent::ValueUpdated {
                value: None,
                name: Some(_),
                ..
            }]
        ));
        assert_eq!(c.value("ring.effect"), None);
    }

    #[test]
    fn toc_cache_hit_skips_download() {
        let mut cache = MemoryTocCache::new();
        let mut cf = FakeCf::new();
        let mut c = ParamClient::new(ParamClientConfig::default());
        let step = c.connect(Timestamp::ZERO);
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut cache);
        assert_eq!(cf.toc.item_requests, 6);
        let mut cf2 = FakeCf::new();
        let mut c2 = ParamClient::new(ParamClientConfig::default());
        let step = c2.connect(Timestamp::ZERO);
        let sent = pump(&mut c2, &mut cf2, step, Timestamp::ZERO, &mut cache);
        assert_eq!(sent, 1);
        assert_eq!(cf2.toc.item_requests, 0);
        assert_eq!(
            events(&mut c2),
            [ParamEvent::TocReady {
                count: 6,
                from_cache: true
            }]
        );
        assert_eq!(c2.toc(), c.toc());
    }

    #[test]
    fn remote_enoent_when_toc_and_firmware_disagree() {
        // A cached TOC can list a parameter the running firmware lacks.
        let mut cf = FakeCf::new();
        let mut c = connected(&mut cf);
        let mut items: Vec<_> = c.toc().unwrap().iter().cloned().collect();
        items.push(TocItem::new(40, 0x08, "ghost", "p").unwrap());
        c.set_toc(Toc::new(items));
        let now = Timestamp::ZERO;
        let (r, step) = c.read("ghost.p", now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        let (w, step) = c.write("ghost.p", ParamValue::U8(5), now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        let remote = |request| ParamEvent::Failed {
            request,
            error: ParamError::Remote {
                name: "ghost.p".into(),
                errno: ENOENT,
                meaning: "ENOENT: no such item or block",
            },
        };
        assert_eq!(events(&mut c), [remote(r), remote(w)]);
    }

    #[test]
    fn read_only_write_gets_no_reply() {
        // If the TOC wrongly calls a read-only parameter writable, the firmware stays silent
        // and the client times out instead of hanging.
        let mut cf = FakeCf::new();
        let mut c = connected(&mut cf);
        let items: Vec<_> = c
            .toc()
            .unwrap()
            .iter()
            .map(|i| TocItem::new(i.id(), i.type_byte() & !0x40, i.group(), i.name()).unwrap())
            .collect();
        c.set_toc(Toc::new(items));
        let (r, step) = c
            .write("deck.bcFlow2", ParamValue::U8(0), Timestamp::ZERO)
            .unwrap();
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        settle(&mut c, &mut cf, Timestamp::ZERO);
        assert!(matches!(
            events(&mut c).as_slice(),
            [ParamEvent::Failed { request, error: ParamError::Timeout { retries: 5, .. } }] if *request == r
        ));
        assert_eq!(cf.params[2].value, [1], "read-only value unchanged");
    }

    #[test]
    fn set_by_name_size_limit() {
        // 1 + (12 + 1) + (10 + 1) + type + 4 = 30 bytes: fits exactly.
        let fits = SetByName::new(&"g".repeat(12), &"n".repeat(10), ParamValue::F32(0.0)).unwrap();
        assert_eq!(ParamMisc::SetByName(fits).encode().data_len(), 30);
        assert!(matches!(
            SetByName::new(&"g".repeat(12), &"n".repeat(11), ParamValue::F32(0.0)),
            Err(NameError::TooLong { len: 31, .. })
        ));
        assert_eq!(
            SetByName::raw("a", "b", 8, RawValue::default()),
            Err(NameError::EmptyValue)
        );
        assert_eq!(SetByNameReply::new("a\0", "b", 0), Err(NameError::Nul));
    }

    #[test]
    fn more_golden_replies() {
        // Unknown id on write: `id u16, ENOENT` (crazyflie-firmware: param_logic.c).
        let w = ParamWrite {
            id: 0x0300,
            value: RawValue::new(&[ENOENT]).unwrap(),
        };
        assert_eq!(w.encode().to_vec(), [0x2E, 0x00, 0x03, 0x02]);
        assert_eq!(
            ParamMisc::DefaultValueReply {
                id: 1,
                result: Err(ENOENT)
            }
            .encode()
            .to_vec(),
            [0x2F, 0x08, 0x01, 0x00, 0x02]
        );
        let info = ParamTocReply(TocReply::Info {
            info: crate::toc::TocInfo { count: 3, crc32: 1 },
            limits: None,
        });
        assert_eq!(info.encode().to_vec(), [0x2C, 0x03, 3, 0, 1, 0, 0, 0]);
        assert_eq!(ParamTocReply::decode(&info.encode()).unwrap(), info);
    }

    #[test]
    fn toc_failure_surfaces() {
        let mut cf = FakeCf::new();
        cf.silent = true;
        let mut c = ParamClient::new(ParamClientConfig::default());
        let step = c.connect(Timestamp::ZERO);
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        settle(&mut c, &mut cf, Timestamp::ZERO);
        assert!(matches!(
            events(&mut c).as_slice(),
            [ParamEvent::TocFailed(TocError::InfoTimeout {
                port: 2,
                retries: 5
            })]
        ));
    }

    fn kind_strategy() -> impl Strategy<Value = ParamKind> {
        (0u8..16).prop_filter_map("valid code", ParamKind::from_code)
    }

    proptest! {
        #[test]
        fn decoders_never_panic(ch in 0u8..4, data in proptest::collection::vec(any::<u8>(), 0..=30)) {
            let p = Packet::new(2, ch, &data).unwrap();
            let _ = ParamTocRequest::decode(&p);
            let _ = ParamTocReply::decode(&p);
            let _ = ParamReadRequest::decode(&p);
            let _ = ParamReadReply::decode(&p);
            let _ = ParamWrite::decode(&p);
            let _ = ParamMisc::decode(&p);
            let _ = decode_request(&p);
            let _ = decode_reply(&p);
            for code in 0..16 {
                if let Some(k) = ParamKind::from_code(code) {
                    let _ = ParamValue::decode(k, &data);
                }
            }
            let mut cf = FakeCf::new();
            let mut c = connected(&mut cf);
            c.handle(&p, Timestamp::ZERO, &mut NoTocCache);
        }

        #[test]
        fn value_round_trip(kind in kind_strategy(), bytes in proptest::array::uniform8(any::<u8>())) {
            let raw = bytes.get(..kind.size()).unwrap();
            let v = ParamValue::decode(kind, raw).unwrap();
            prop_assert_eq!(v.kind(), kind);
            let back = v.to_raw();
            prop_assert_eq!(back.as_slice(), raw);
        }

        #[test]
        fn message_round_trips(id in any::<u16>(), status in any::<u8>(), errno in 1u8..,
                               v in proptest::collection::vec(any::<u8>(), 0..=8),
                               g in "[a-z]{0,10}", n in "[a-z]{0,10}", ty in any::<u8>()) {
            let raw = RawValue::new(&v).unwrap();
            for t in [TocRequest::GetInfo, TocRequest::GetItem { id }] {
                prop_assert_eq!(ParamTocRequest::decode(&ParamTocRequest(t).encode()).unwrap(), ParamTocRequest(t));
            }
            let info = ParamTocReply(TocReply::Info { info: crate::toc::TocInfo { count: id, crc32: u32::from(id) << 8 }, limits: None });
            prop_assert_eq!(ParamTocReply::decode(&info.encode()).unwrap(), info);
            let item = ParamTocReply(TocReply::Item(TocItem::new(id, ty, &g, &n).unwrap()));
            prop_assert_eq!(ParamTocReply::decode(&item.encode()).unwrap(), item);
            let r = ParamReadRequest { id };
            prop_assert_eq!(ParamReadRequest::decode(&r.encode()).unwrap(), r);
            let r = ParamReadReply { id, status, value: raw };
            prop_assert_eq!(ParamReadReply::decode(&r.encode()).unwrap(), r);
            let w = ParamWrite { id, value: raw };
            prop_assert_eq!(ParamWrite::decode(&w.encode()).unwrap(), w);
            let nonempty = RawValue::new(if v.is_empty() { &[0] } else { &v }).unwrap();
            let mut msgs = vec![
                ParamMisc::SetByNameReply(SetByNameReply::new(&g, &n, status).unwrap()),
                ParamMisc::ValueUpdated { id, value: raw },
                ParamMisc::GetExtendedType { id },
                ParamMisc::ExtendedTypeReply { id, result: Ok(status) },
                ParamMisc::ExtendedTypeReply { id, result: Err(errno) },
                ParamMisc::GetDefaultValue { id },
                ParamMisc::DefaultValueReply { id, result: Ok(nonempty) },
                ParamMisc::DefaultValueReply { id, result: Err(errno) },
            ];
            if let Ok(s) = SetByName::raw(&g, &n, ty, nonempty) {
                msgs.push(ParamMisc::SetByName(s));
            }
            for m in msgs {
                prop_assert_eq!(ParamMisc::decode(&m.encode()).unwrap(), m);
            }
        }
    }
}
