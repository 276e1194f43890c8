//! Port 5: the logging subsystem: variable types, messages and the [`LogClient`] state
//! machine.
//!
//! Channels (crazyflie-firmware: src/modules/src/log.c `TOC_CH`, `CONTROL_CH`, `LOG_CH`):
//!
//! | ch | request | reply |
//! |---|---|---|
//! | 0 | TOC (see [`crate::toc`]); the info reply adds `max_blocks u8, max_ops u8` | |
//! | 1 | `06, block, {type u8, id u16}×n` CREATE_BLOCK_V2 | `cmd, block, errno` |
//! | 1 | `07, block, {type u8, id u16}×n` APPEND_BLOCK_V2 | `cmd, block, errno` |
//! | 1 | `03, block, period u8` START (10 ms units) | `cmd, block, errno` |
//! | 1 | `08, block, period u16` START_BLOCK_V2 (ms) | `cmd, block, errno` |
//! | 1 | `04, block` STOP, `02, block` DELETE, `05` RESET | `cmd, block, errno` |
//! | 2 | (Crazyflie to host) | `block u8, timestamp u24 ms, values…` |
//!
//! Firmware rules the client relies on (log.c `logControlProcess`, `logCreateBlockV2`,
//! `logAppendBlockV2`): every control request gets a three-byte reply whose last byte is the
//! errno (an unknown command gives ENOEXEC); a block holds at most 26 data bytes (E2BIG); 16
//! blocks (ENOMEM) and 128 variables in all (ENOMEM); an unknown variable or block gives
//! ENOENT; creating an existing block id gives EEXIST. A create or append that fails half-way
//! leaves the block allocated with the variables added so far, so the client deletes it. Blocks
//! keep running after the link is lost, so the client sends RESET on connect. Period 0 means
//! "send once".

use std::collections::{BTreeMap, VecDeque};

use streamline_core::Timestamp;
use thiserror::Error;

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::packet::{Packet, port};
use crate::toc::{
    LogLimits, RetryPolicy, Step, Toc, TocCache, TocError, TocFetcher, TocFetcherConfig,
    errno_meaning, finish,
};
use crate::wire::{Reader, Writer};

/// Channel of block control commands and their replies.
pub const CONTROL_CHANNEL: u8 = 1;
/// Channel of log data.
pub const DATA_CHANNEL: u8 = 2;

/// Control command: delete a block.
pub const CMD_DELETE_BLOCK: u8 = 2;
/// Control command: start a block, period in 10 ms units (u8).
pub const CMD_START_BLOCK: u8 = 3;
/// Control command: stop a block.
pub const CMD_STOP_BLOCK: u8 = 4;
/// Control command: stop and delete every block.
pub const CMD_RESET: u8 = 5;
/// Control command: create a block with 16-bit variable ids.
pub const CMD_CREATE_BLOCK_V2: u8 = 6;
/// Control command: add variables to a block, 16-bit ids.
pub const CMD_APPEND_BLOCK_V2: u8 = 7;
/// Control command: start a block, period in milliseconds (u16).
pub const CMD_START_BLOCK_V2: u8 = 8;

/// errno: no such block or variable.
pub const ENOENT: u8 = 2;
/// errno: block would exceed 26 bytes.
pub const E2BIG: u8 = 7;
/// errno: unknown control command.
pub const ENOEXEC: u8 = 8;
/// errno: no block or variable slot left.
pub const ENOMEM: u8 = 12;
/// errno: block id already in use.
pub const EEXIST: u8 = 17;

/// Most value bytes one block carries (`LOG_MAX_LEN`: 30 minus block id and timestamp).
pub const MAX_BLOCK_DATA: usize = 26;
/// Most variables one create or append packet carries: (30 - 2) / 3.
pub const MAX_OPS_PER_PACKET: usize = 9;

/// A log variable type (crazyflie-firmware: src/modules/interface/log.h `LOG_UINT8`..`LOG_FP16`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LogType {
    /// 1
    U8,
    /// 2
    U16,
    /// 3
    U32,
    /// 4
    I8,
    /// 5
    I16,
    /// 6
    I32,
    /// 7
    F32,
    /// 8: IEEE half precision
    F16,
}

impl LogType {
    /// The type for a code; only the low nibble counts (the TOC type byte may carry flags
    /// such as 0x20 core and 0x40 by-function in its high nibble).
    pub const fn from_code(code: u8) -> Option<LogType> {
        Some(match code & 0x0F {
            1 => LogType::U8,
            2 => LogType::U16,
            3 => LogType::U32,
            4 => LogType::I8,
            5 => LogType::I16,
            6 => LogType::I32,
            7 => LogType::F32,
            8 => LogType::F16,
            _ => return None,
        })
    }

    /// The type code.
    pub const fn code(self) -> u8 {
        match self {
            LogType::U8 => 1,
            LogType::U16 => 2,
            LogType::U32 => 3,
            LogType::I8 => 4,
            LogType::I16 => 5,
            LogType::I32 => 6,
            LogType::F32 => 7,
            LogType::F16 => 8,
        }
    }

    /// Bytes on the wire.
    pub const fn size(self) -> usize {
        match self {
            LogType::U8 | LogType::I8 => 1,
            LogType::U16 | LogType::I16 | LogType::F16 => 2,
            LogType::U32 | LogType::I32 | LogType::F32 => 4,
        }
    }

    /// C name as cflib spells it.
    pub const fn name(self) -> &'static str {
        match self {
            LogType::U8 => "uint8_t",
            LogType::U16 => "uint16_t",
            LogType::U32 => "uint32_t",
            LogType::I8 => "int8_t",
            LogType::I16 => "int16_t",
            LogType::I32 => "int32_t",
            LogType::F32 => "float",
            LogType::F16 => "FP16",
        }
    }
}

/// IEEE 754 binary16 bits to `f32`, exact for every input (subnormals, infinities, NaN
/// payloads included).
pub fn f16_to_f32(bits: u16) -> f32 {
    let sign = u32::from(bits >> 15) << 31;
    let exp = u32::from((bits >> 10) & 0x1F);
    let mant = u32::from(bits & 0x3FF);
    match exp {
        0 => {
            // Zero or subnormal: mant × 2^-24, exact in f32.
            let v = mant as f32 * (1.0 / 16_777_216.0);
            if sign != 0 { -v } else { v }
        }
        31 => f32::from_bits(sign | 0x7F80_0000 | (mant << 13)),
        _ => f32::from_bits(sign | ((exp + 112) << 23) | (mant << 13)),
    }
}

/// `f32` to IEEE 754 binary16 bits, rounding to nearest even; overflow gives infinity, NaN
/// stays NaN (the firmware's `single2half` does the same for log data).
pub fn f32_to_f16(v: f32) -> u16 {
    let x = v.to_bits();
    let sign = ((x >> 16) & 0x8000) as u16;
    let exp = ((x >> 23) & 0xFF) as i32;
    let mant = x & 0x7F_FFFF;
    if exp == 255 {
        let nan = if mant != 0 {
            0x200 | (mant >> 13) as u16
        } else {
            0
        };
        return sign | 0x7C00 | nan;
    }
    let e = exp - 112;
    if e >= 31 {
        return sign | 0x7C00;
    }
    let round = |kept: u32, rem: u32, half: u32| -> u32 {
        if rem > half || (rem == half && kept & 1 == 1) {
            kept + 1
        } else {
            kept
        }
    };
    if e <= 0 {
        if e < -10 {
            return sign;
        }
        let m = mant | 0x80_0000;
        let shift = (14 - e) as u32;
        let kept = m >> shift;
        let rem = m & ((1 << shift) - 1);
        // A carry into bit 10 yields the smallest normal number, which is the right encoding.
        return sign | round(kept, rem, 1 << (shift - 1)) as u16;
    }
    let h = ((e as u32) << 10) | (mant >> 13);
    // A carry out of the mantissa bumps the exponent, up to infinity: also right.
    sign | round(h, mant & 0x1FFF, 0x1000) as u16
}

/// A decoded log value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LogValue {
    /// uint8_t
    U8(u8),
    /// uint16_t
    U16(u16),
    /// uint32_t
    U32(u32),
    /// int8_t
    I8(i8),
    /// int16_t
    I16(i16),
    /// int32_t
    I32(i32),
    /// float
    F32(f32),
    /// FP16, widened to `f32` exactly
    F16(f32),
}

impl LogValue {
    /// Read one value of `ty`.
    pub fn read(ty: LogType, r: &mut Reader<'_>) -> Result<LogValue, DecodeError> {
        Ok(match ty {
            LogType::U8 => LogValue::U8(r.u8()?),
            LogType::U16 => LogValue::U16(r.u16()?),
            LogType::U32 => LogValue::U32(r.u32()?),
            LogType::I8 => LogValue::I8(r.i8()?),
            LogType::I16 => LogValue::I16(r.i16()?),
            LogType::I32 => LogValue::I32(r.i32()?),
            LogType::F32 => LogValue::F32(r.f32()?),
            LogType::F16 => LogValue::F16(f16_to_f32(r.u16()?)),
        })
    }

    /// The value as a double.
    pub fn as_f64(&self) -> f64 {
        match *self {
            LogValue::U8(v) => v.into(),
            LogValue::U16(v) => v.into(),
            LogValue::U32(v) => v.into(),
            LogValue::I8(v) => v.into(),
            LogValue::I16(v) => v.into(),
            LogValue::I32(v) => v.into(),
            LogValue::F32(v) | LogValue::F16(v) => v.into(),
        }
    }
}

/// One variable in a create or append packet: `type u8, id u16`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct LogOp {
    /// low nibble: type sent; high nibble: storage type (only read by the firmware for raw
    /// memory entries, id 0xFFFF, which this crate does not build)
    pub type_byte: u8,
    /// TOC id of the variable
    pub id: u16,
}

impl LogOp {
    /// A TOC variable fetched as `fetch`; the storage nibble repeats it, as cflib sends it
    /// (`fetch | stored << 4` with stored = fetch, e.g. 0x77 float, 0x88 FP16).
    pub const fn toc(id: u16, fetch: LogType) -> LogOp {
        LogOp {
            type_byte: fetch.code() | fetch.code() << 4,
            id,
        }
    }
}

/// The variables of one create or append packet: at most [`MAX_OPS_PER_PACKET`].
#[derive(Debug, Clone, PartialEq, Eq, Hash, Default)]
pub struct LogOps(Vec<LogOp>);

impl LogOps {
    /// `None` if more than [`MAX_OPS_PER_PACKET`] ops.
    pub fn new(ops: Vec<LogOp>) -> Option<LogOps> {
        (ops.len() <= MAX_OPS_PER_PACKET).then_some(LogOps(ops))
    }

    /// The ops.
    pub fn as_slice(&self) -> &[LogOp] {
        &self.0
    }
}

/// Port 5 channel 1 request: a block control command.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum LogControl {
    /// `06, block, ops`
    CreateBlock {
        /// block id
        block: u8,
        /// first variables
        ops: LogOps,
    },
    /// `07, block, ops`
    AppendBlock {
        /// block id
        block: u8,
        /// further variables
        ops: LogOps,
    },
    /// `02, block`
    DeleteBlock {
        /// block id
        block: u8,
    },
    /// `03, block, period` (what cflib sends)
    StartBlock {
        /// block id
        block: u8,
        /// period in units of 10 ms (0 = send once)
        period_10ms: u8,
    },
    /// `08, block, period u16`
    StartBlockV2 {
        /// block id
        block: u8,
        /// period, milliseconds (0 = send once)
        period_ms: u16,
    },
    /// `04, block`
    StopBlock {
        /// block id
        block: u8,
    },
    /// `05`
    Reset,
}

impl LogControl {
    /// The command byte.
    pub const fn command(&self) -> u8 {
        match self {
            LogControl::CreateBlock { .. } => CMD_CREATE_BLOCK_V2,
            LogControl::AppendBlock { .. } => CMD_APPEND_BLOCK_V2,
            LogControl::DeleteBlock { .. } => CMD_DELETE_BLOCK,
            LogControl::StartBlock { .. } => CMD_START_BLOCK,
            LogControl::StartBlockV2 { .. } => CMD_START_BLOCK_V2,
            LogControl::StopBlock { .. } => CMD_STOP_BLOCK,
            LogControl::Reset => CMD_RESET,
        }
    }

    /// The block the command is about (`None` for reset).
    pub const fn block(&self) -> Option<u8> {
        match *self {
            LogControl::CreateBlock { block, .. }
            | LogControl::AppendBlock { block, .. }
            | LogControl::DeleteBlock { block }
            | LogControl::StartBlock { block, .. }
            | LogControl::StartBlockV2 { block, .. }
            | LogControl::StopBlock { block } => Some(block),
            LogControl::Reset => None,
        }
    }
}

impl Command for LogControl {
    const PORT: u8 = port::LOG;
    const CHANNEL: u8 = CONTROL_CHANNEL;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.command());
        match self {
            LogControl::CreateBlock { block, ops } | LogControl::AppendBlock { block, ops } => {
                w.u8(*block);
                for op in ops.as_slice() {
                    w.u8(op.type_byte).u16(op.id);
                }
            }
            LogControl::DeleteBlock { block } | LogControl::StopBlock { block } => {
                w.u8(*block);
            }
            LogControl::StartBlock { block, period_10ms } => {
                w.u8(*block).u8(*period_10ms);
            }
            LogControl::StartBlockV2 { block, period_ms } => {
                w.u8(*block).u16(*period_ms);
            }
            LogControl::Reset => {}
        }
        finish(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        const WHAT: &str = "log control";
        Self::check_port(packet, WHAT)?;
        let mut r = Reader::new(packet.data(), WHAT);
        let msg = match r.u8()? {
            cmd @ (CMD_CREATE_BLOCK_V2 | CMD_APPEND_BLOCK_V2) => {
                let block = r.u8()?;
                if r.remaining().len() % 3 != 0 {
                    return Err(DecodeError::Invalid {
                        what: WHAT,
                        offset: r.offset(),
                        reason: "variable list is not a multiple of 3 bytes",
                    });
                }
                let mut ops = Vec::new();
                while !r.remaining().is_empty() {
                    ops.push(LogOp {
                        type_byte: r.u8()?,
                        id: r.u16()?,
                    });
                }
                // At most 28 bytes remain after command and block, so at most 9 ops.
                let ops = LogOps::new(ops).ok_or(DecodeError::Invalid {
                    what: WHAT,
                    offset: 2,
                    reason: "too many variables",
                })?;
                if cmd == CMD_CREATE_BLOCK_V2 {
                    LogControl::CreateBlock { block, ops }
                } else {
                    LogControl::AppendBlock { block, ops }
                }
            }
            CMD_DELETE_BLOCK => LogControl::DeleteBlock { block: r.u8()? },
            CMD_START_BLOCK => LogControl::StartBlock {
                block: r.u8()?,
                period_10ms: r.u8()?,
            },
            CMD_START_BLOCK_V2 => LogControl::StartBlockV2 {
                block: r.u8()?,
                period_ms: r.u16()?,
            },
            CMD_STOP_BLOCK => LogControl::StopBlock { block: r.u8()? },
            CMD_RESET => LogControl::Reset,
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

impl Describe for LogControl {
    fn kind(&self) -> &'static str {
        match self {
            LogControl::CreateBlock { .. } => "log_create_block",
            LogControl::AppendBlock { .. } => "log_append_block",
            LogControl::DeleteBlock { .. } => "log_delete_block",
            LogControl::StartBlock { .. } => "log_start_block",
            LogControl::StartBlockV2 { .. } => "log_start_block_v2",
            LogControl::StopBlock { .. } => "log_stop_block",
            LogControl::Reset => "log_reset",
        }
    }

    fn fields(&self) -> Vec<Field> {
        let mut f = Vec::new();
        if let Some(b) = self.block() {
            f.push(Field::new("block", Value::Int(b.into())));
        }
        match self {
            LogControl::CreateBlock { ops, .. } | LogControl::AppendBlock { ops, .. } => {
                for op in ops.as_slice() {
                    f.push(Field::new("type", Value::Int(op.type_byte.into())));
                    f.push(Field::new("id", Value::Int(op.id.into())));
                }
            }
            LogControl::StartBlock { period_10ms, .. } => {
                f.push(Field::with_unit(
                    "period",
                    f64::from(*period_10ms) * 0.01,
                    "s",
                ));
            }
            LogControl::StartBlockV2 { period_ms, .. } => {
                f.push(Field::with_unit(
                    "period",
                    f64::from(*period_ms) * 0.001,
                    "s",
                ));
            }
            _ => {}
        }
        f
    }
}

/// Port 5 channel 1 reply: `cmd, block, errno`.
///
/// START's request `03, block, period` has the same layout, so which of [`LogControl`] and
/// this type applies depends on the direction. The reply to RESET echoes whatever byte 1 of
/// the firmware's packet buffer held; ignore its `block`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct LogControlReply {
    /// command answered
    pub command: u8,
    /// block id from the request
    pub block: u8,
    /// 0 on success, else ENOENT, E2BIG, ENOEXEC, ENOMEM or EEXIST
    pub errno: u8,
}

impl Command for LogControlReply {
    const PORT: u8 = port::LOG;
    const CHANNEL: u8 = CONTROL_CHANNEL;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.command).u8(self.block).u8(self.errno);
        finish(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        const WHAT: &str = "log control reply";
        Self::check_port(packet, WHAT)?;
        let mut r = Reader::new(packet.data(), WHAT);
        let reply = LogControlReply {
            command: r.u8()?,
            block: r.u8()?,
            errno: r.u8()?,
        };
        r.finish()?;
        Ok(reply)
    }
}

impl Describe for LogControlReply {
    fn kind(&self) -> &'static str {
        "log_control_reply"
    }

    fn fields(&self) -> Vec<Field> {
        vec![
            Field::new("command", Value::Int(self.command.into())),
            Field::new("block", Value::Int(self.block.into())),
            Field::new("errno", Value::Int(self.errno.into())),
        ]
    }
}

/// Port 5 channel 2: one sample of a block, `block u8, timestamp u24, values…`.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct LogData {
    block: u8,
    timestamp_ms: u32,
    len: u8,
    data: [u8; MAX_BLOCK_DATA],
}

impl LogData {
    /// A sample; `None` if `values` exceeds [`MAX_BLOCK_DATA`] bytes. The timestamp keeps
    /// its low 24 bits, as on the wire.
    pub fn new(block: u8, timestamp_ms: u32, values: &[u8]) -> Option<LogData> {
        if values.len() > MAX_BLOCK_DATA {
            return None;
        }
        let mut data = [0u8; MAX_BLOCK_DATA];
        data[..values.len()].copy_from_slice(values);
        Some(LogData {
            block,
            timestamp_ms: timestamp_ms & 0xFF_FFFF,
            len: values.len() as u8,
            data,
        })
    }

    /// Block id.
    pub fn block(&self) -> u8 {
        self.block
    }

    /// Firmware tick at sampling, milliseconds since boot modulo 2^24 (wraps every 4.66 h).
    pub fn timestamp_ms(&self) -> u32 {
        self.timestamp_ms
    }

    /// Value bytes, in block order.
    pub fn values(&self) -> &[u8] {
        self.data.get(..self.len as usize).unwrap_or(&[])
    }
}

impl std::fmt::Debug for LogData {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogData")
            .field("block", &self.block)
            .field("timestamp_ms", &self.timestamp_ms)
            .field("values", &format_args!("{:02x?}", self.values()))
            .finish()
    }
}

impl Command for LogData {
    const PORT: u8 = port::LOG;
    const CHANNEL: u8 = DATA_CHANNEL;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.block).u24(self.timestamp_ms).bytes(self.values());
        finish(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        const WHAT: &str = "log data";
        Self::check_port(packet, WHAT)?;
        let mut r = Reader::new(packet.data(), WHAT);
        let block = r.u8()?;
        let ts = r.u24()?;
        // A packet holds at most 30 bytes, so at most 26 remain.
        LogData::new(block, ts, r.remaining()).ok_or(DecodeError::Invalid {
            what: WHAT,
            offset: 4,
            reason: "more than 26 value bytes",
        })
    }
}

impl Describe for LogData {
    fn kind(&self) -> &'static str {
        "log_data"
    }

    fn fields(&self) -> Vec<Field> {
        vec![
            Field::new("block", Value::Int(self.block.into())),
            Field::with_unit("timestamp", f64::from(self.timestamp_ms) * 0.001, "s"),
            Field::new("values", Value::Bytes(self.values().to_vec())),
        ]
    }
}

crate::toc::toc_port_messages!(LogTocRequest, LogTocReply, port::LOG, true, "log");

/// Decode a port-5 packet sent by the host (TOC request or block control), for display.
pub fn decode_request(packet: &Packet) -> Result<Box<dyn Describe>, DecodeError> {
    Ok(match packet.channel() {
        0 => Box::new(LogTocRequest::decode(packet)?),
        CONTROL_CHANNEL => Box::new(LogControl::decode(packet)?),
        _ => Box::new(LogData::decode(packet)?),
    })
}

/// Decode a port-5 packet sent by the Crazyflie (TOC reply, control reply or data), for
/// display.
pub fn decode_reply(packet: &Packet) -> Result<Box<dyn Describe>, DecodeError> {
    Ok(match packet.channel() {
        0 => Box::new(LogTocReply::decode(packet)?),
        CONTROL_CHANNEL => Box::new(LogControlReply::decode(packet)?),
        _ => Box::new(LogData::decode(packet)?),
    })
}

/// A variable to log: `group.name`, fetched as its TOC type or converted on board.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct LogVariable {
    /// `group.name`
    pub name: String,
    /// type to send it as; `None` = the TOC type
    pub fetch: Option<LogType>,
}

/// What to put in a log block, before it is resolved against the TOC.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Default)]
pub struct LogBlockSpec {
    /// variables, in the order their values appear in each sample
    pub variables: Vec<LogVariable>,
}

impl LogBlockSpec {
    /// An empty block.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add `name` fetched as its TOC type.
    pub fn var(mut self, name: &str) -> Self {
        self.variables.push(LogVariable {
            name: name.to_owned(),
            fetch: None,
        });
        self
    }

    /// Add `name` fetched as `fetch` (e.g. FP16 to halve a float's size).
    pub fn var_as(mut self, name: &str, fetch: LogType) -> Self {
        self.variables.push(LogVariable {
            name: name.to_owned(),
            fetch: Some(fetch),
        });
        self
    }
}

/// A variable of a block, resolved through the TOC.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ResolvedVariable {
    /// `group.name`
    pub name: String,
    /// TOC id
    pub id: u16,
    /// type on the wire
    pub fetch: LogType,
}

/// Why a log operation was refused or failed.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum LogError {
    /// the TOC has not been downloaded yet
    #[error("log TOC not downloaded yet")]
    TocNotReady,
    /// no such variable in the TOC
    #[error("no log variable named {0} in the TOC")]
    UnknownVariable(String),
    /// the TOC type byte names no log type
    #[error("log variable {name} has unsupported type byte 0x{type_byte:02x}")]
    UnsupportedType {
        /// variable
        name: String,
        /// raw TOC type byte
        type_byte: u8,
    },
    /// more than 26 value bytes
    #[error("log block needs {bytes} bytes; at most 26 fit one packet")]
    BlockTooLarge {
        /// value bytes the block would need
        bytes: usize,
    },
    /// a block without variables
    #[error("log block has no variables")]
    EmptyBlock,
    /// all blocks the Crazyflie allows are in use
    #[error("all {max} log blocks are in use")]
    TooManyBlocks {
        /// the Crazyflie's limit
        max: usize,
    },
    /// the variables of all blocks exceed the Crazyflie's limit
    #[error("log blocks would hold {ops} variables; the Crazyflie allows {max}")]
    TooManyVariables {
        /// variables over all blocks with this one
        ops: usize,
        /// the Crazyflie's limit
        max: usize,
    },
    /// no such block in this client
    #[error("no log block {0}")]
    UnknownBlock(u8),
    /// period 0 would mean a single sample
    #[error("log period must be at least 1 ms")]
    ZeroPeriod,
    /// the Crazyflie answered with an errno
    #[error("Crazyflie refused log command {command} for block {block}: errno {errno} ({meaning})")]
    Remote {
        /// command byte
        command: u8,
        /// block id
        block: u8,
        /// errno
        errno: u8,
        /// its meaning
        meaning: &'static str,
    },
    /// no reply after all retries
    #[error("log command {command} for block {block} got no reply after {retries} retries")]
    Timeout {
        /// command byte
        command: u8,
        /// block id (0 for reset)
        block: u8,
        /// resends made
        retries: u32,
    },
}

/// One decoded sample.
#[derive(Debug, Clone, PartialEq)]
pub struct LogRecord {
    /// block id
    pub block: u8,
    /// firmware time of the sample, milliseconds since boot, unwrapped past 2^24
    pub timestamp_ms: u64,
    /// `(group.name, value)` in block order
    pub values: Vec<(String, LogValue)>,
}

/// What a [`LogClient`] reports.
#[derive(Debug, Clone, PartialEq)]
pub enum LogEvent {
    /// RESET acknowledged; the TOC download starts
    ResetDone,
    /// the TOC is known; blocks can be created
    TocReady {
        /// number of variables
        count: usize,
        /// true if no item was downloaded
        from_cache: bool,
        /// the Crazyflie's block limits
        limits: Option<LogLimits>,
    },
    /// the TOC download failed
    TocFailed(TocError),
    /// RESET got no reply
    ResetFailed(LogError),
    /// a block exists on the Crazyflie with all its variables
    BlockCreated(u8),
    /// a block started sampling
    BlockStarted {
        /// block id
        block: u8,
        /// period, milliseconds
        period_ms: u16,
    },
    /// a block stopped
    BlockStopped(u8),
    /// a block was deleted
    BlockDeleted(u8),
    /// a block command failed; queued commands for it are dropped
    BlockFailed {
        /// block id
        block: u8,
        /// what went wrong
        error: LogError,
    },
    /// a sample
    Data(LogRecord),
    /// a sample that does not match its block's layout
    BadData {
        /// block id
        block: u8,
        /// why
        error: DecodeError,
    },
}

/// Settings of a [`LogClient`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LogClientConfig {
    /// TOC download settings
    pub toc: TocFetcherConfig,
    /// timeouts and retries of control commands
    pub retry: RetryPolicy,
}

/// Why a control command is queued, which decides what its reply means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Purpose {
    /// asked for by the user (or the create sequence)
    User,
    /// clearing a half-built block before building it again after a lost reply
    Rebuild,
    /// freeing a block whose creation failed
    Cleanup,
}

#[derive(Debug, Clone)]
struct Cmd {
    msg: LogControl,
    purpose: Purpose,
}

#[derive(Debug, Clone)]
struct InFlight {
    cmd: Cmd,
    packet: Packet,
    sent: Timestamp,
    retries: u32,
}

/// Client-side state of one log block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlockState {
    /// create/append in progress
    Creating,
    /// exists on the Crazyflie, not sampling
    Stopped,
    /// sampling at this period, milliseconds
    Running(u16),
    /// a command failed; the block may be in any state on the Crazyflie
    Failed,
}

#[derive(Debug, Clone)]
struct Block {
    vars: Vec<ResolvedVariable>,
    state: BlockState,
    queue: VecDeque<Cmd>,
    in_flight: Option<InFlight>,
    /// times the create sequence was restarted after a lost reply
    rebuilds: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Idle,
    Resetting,
    FetchingToc,
    Ready,
    Failed,
}

/// Maps the 24-bit firmware timestamps onto one monotone 64-bit millisecond line.
///
/// Consecutive samples are at most seconds apart, far less than half the 2^24 ms range, so
/// the step between two timestamps is read as a signed 24-bit difference.
#[derive(Debug, Clone, Copy, Default)]
struct Unwrapper {
    last: Option<(u32, u64)>,
}

impl Unwrapper {
    fn unwrap(&mut self, raw: u32) -> u64 {
        let raw = raw & 0xFF_FFFF;
        let Some((last_raw, last)) = self.last else {
            self.last = Some((raw, u64::from(raw)));
            return u64::from(raw);
        };
        let delta = raw.wrapping_sub(last_raw) & 0xFF_FFFF;
        if delta < 1 << 23 {
            let t = last + u64::from(delta);
            self.last = Some((raw, t));
            t
        } else {
            // An older sample than the last one (never seen on one port, which is ordered):
            // place it before without moving the line back.
            last.saturating_sub(u64::from((1 << 24) - delta))
        }
    }
}

/// The log client of one Crazyflie.
///
/// [`connect`](Self::connect) sends RESET (blocks survive a lost link) and then downloads the
/// TOC. [`create_block`](Self::create_block), [`start_block`](Self::start_block),
/// [`stop_block`](Self::stop_block) and [`delete_block`](Self::delete_block) queue commands
/// per block, one in flight at a time; feed every port-5 packet to [`handle`](Self::handle),
/// call [`poll`](Self::poll) at the deadline and drain [`poll_event`](Self::poll_event).
///
/// A create or append whose reply is lost cannot simply be resent (an append would add its
/// variables twice), so the client deletes the block and builds it again.
#[derive(Debug, Clone)]
pub struct LogClient {
    config: LogClientConfig,
    fetcher: TocFetcher,
    phase: Phase,
    reset: Option<(Timestamp, u32, Packet)>,
    toc: Option<Toc>,
    limits: Option<LogLimits>,
    blocks: BTreeMap<u8, Block>,
    events: VecDeque<LogEvent>,
    clock: Unwrapper,
}

impl LogClient {
    /// A client that has not connected.
    pub fn new(config: LogClientConfig) -> LogClient {
        LogClient {
            config,
            fetcher: TocFetcher::new(port::LOG, true, config.toc),
            phase: Phase::Idle,
            reset: None,
            toc: None,
            limits: None,
            blocks: BTreeMap::new(),
            events: VecDeque::new(),
            clock: Unwrapper::default(),
        }
    }

    /// Start over on a (new) connection: sends RESET, forgets all blocks; the TOC download
    /// follows the reset's reply.
    pub fn connect(&mut self, now: Timestamp) -> Step {
        self.blocks.clear();
        self.fetcher = TocFetcher::new(port::LOG, true, self.config.toc);
        self.toc = None;
        self.limits = None;
        self.clock = Unwrapper::default();
        self.phase = Phase::Resetting;
        let packet = LogControl::Reset.encode();
        self.reset = Some((now, 0, packet));
        Step {
            send: vec![packet],
            deadline: self.deadline(),
        }
    }

    /// The TOC, once known.
    pub fn toc(&self) -> Option<&Toc> {
        self.toc.as_ref()
    }

    /// True once blocks can be created.
    pub fn is_ready(&self) -> bool {
        self.phase == Phase::Ready
    }

    /// State of block `id`.
    pub fn block_state(&self, id: u8) -> Option<BlockState> {
        self.blocks.get(&id).map(|b| b.state)
    }

    /// Variables of block `id`.
    pub fn block_variables(&self, id: u8) -> Option<&[ResolvedVariable]> {
        self.blocks.get(&id).map(|b| b.vars.as_slice())
    }

    /// Next event, oldest first.
    pub fn poll_event(&mut self) -> Option<LogEvent> {
        self.events.pop_front()
    }

    /// Earliest deadline of anything in flight.
    pub fn deadline(&self) -> Option<Timestamp> {
        let timeout = self.config.retry.timeout;
        let reset = self.reset.map(|(t, _, _)| t + timeout);
        let blocks = self
            .blocks
            .values()
            .filter_map(|b| b.in_flight.as_ref().map(|f| f.sent + timeout))
            .min();
        [reset, blocks, self.fetcher.deadline()]
            .into_iter()
            .flatten()
            .min()
    }

    /// Resolve `spec` against the TOC and check it fits one block.
    pub fn resolve(&self, spec: &LogBlockSpec) -> Result<Vec<ResolvedVariable>, LogError> {
        let toc = self.toc.as_ref().ok_or(LogError::TocNotReady)?;
        resolve(toc, spec)
    }

    /// Create a block on the Crazyflie: CREATE with the first 9 variables, APPEND for the
    /// rest. Returns the block id (the lowest free one from 1, as cflib numbers them).
    pub fn create_block(
        &mut self,
        spec: &LogBlockSpec,
        now: Timestamp,
    ) -> Result<(u8, Step), LogError> {
        if self.phase != Phase::Ready {
            return Err(LogError::TocNotReady);
        }
        let vars = self.resolve(spec)?;
        let limits = self.limits.unwrap_or(LogLimits {
            max_blocks: 16,
            max_ops: 128,
        });
        let max_blocks = usize::from(limits.max_blocks);
        if self.blocks.len() >= max_blocks {
            return Err(LogError::TooManyBlocks { max: max_blocks });
        }
        let ops = vars.len() + self.blocks.values().map(|b| b.vars.len()).sum::<usize>();
        if ops > usize::from(limits.max_ops) {
            return Err(LogError::TooManyVariables {
                ops,
                max: limits.max_ops.into(),
            });
        }
        let id = (1..=u8::MAX)
            .chain(std::iter::once(0))
            .find(|id| !self.blocks.contains_key(id))
            .ok_or(LogError::TooManyBlocks { max: 256 })?;
        let queue = build_cmds(id, &vars).into();
        self.blocks.insert(
            id,
            Block {
                vars,
                state: BlockState::Creating,
                queue,
                in_flight: None,
                rebuilds: 0,
            },
        );
        let mut send = Vec::new();
        self.kick(id, now, &mut send);
        Ok((
            id,
            Step {
                send,
                deadline: self.deadline(),
            },
        ))
    }

    /// Start block `id` sampling every `period_ms` milliseconds (queued behind its creation
    /// if that is still running). Uses START (10 ms units, what cflib and every firmware
    /// speak) when the period is a multiple of 10 ms up to 2550 ms, else START_BLOCK_V2.
    pub fn start_block(
        &mut self,
        id: u8,
        period_ms: u16,
        now: Timestamp,
    ) -> Result<Step, LogError> {
        if period_ms == 0 {
            return Err(LogError::ZeroPeriod);
        }
        let msg = match u8::try_from(period_ms / 10) {
            Ok(p) if period_ms % 10 == 0 => LogControl::StartBlock {
                block: id,
                period_10ms: p,
            },
            _ => LogControl::StartBlockV2 {
                block: id,
                period_ms,
            },
        };
        self.enqueue(id, msg, now)
    }

    /// Stop block `id`; it stays allocated.
    pub fn stop_block(&mut self, id: u8, now: Timestamp) -> Result<Step, LogError> {
        self.enqueue(id, LogControl::StopBlock { block: id }, now)
    }

    /// Delete block `id`, freeing its slot on the Crazyflie.
    pub fn delete_block(&mut self, id: u8, now: Timestamp) -> Result<Step, LogError> {
        self.enqueue(id, LogControl::DeleteBlock { block: id }, now)
    }

    fn enqueue(&mut self, id: u8, msg: LogControl, now: Timestamp) -> Result<Step, LogError> {
        let block = self.blocks.get_mut(&id).ok_or(LogError::UnknownBlock(id))?;
        block.queue.push_back(Cmd {
            msg,
            purpose: Purpose::User,
        });
        let mut send = Vec::new();
        self.kick(id, now, &mut send);
        Ok(Step {
            send,
            deadline: self.deadline(),
        })
    }

    /// Send the next queued command of block `id` if none is in flight.
    fn kick(&mut self, id: u8, now: Timestamp, send: &mut Vec<Packet>) {
        let Some(block) = self.blocks.get_mut(&id) else {
            return;
        };
        if block.in_flight.is_some() {
            return;
        }
        if let Some(cmd) = block.queue.pop_front() {
            let packet = cmd.msg.encode();
            send.push(packet);
            block.in_flight = Some(InFlight {
                cmd,
                packet,
                sent: now,
                retries: 0,
            });
        }
    }

    /// Feed a packet from port 5 (others are ignored).
    pub fn handle(&mut self, packet: &Packet, now: Timestamp, cache: &mut dyn TocCache) -> Step {
        let mut send = Vec::new();
        if packet.port() == port::LOG {
            match packet.channel() {
                0 => {
                    send = self.fetcher.handle(packet, now, cache).send;
                    self.check_fetcher();
                }
                CONTROL_CHANNEL => {
                    if let Ok(reply) = LogControlReply::decode(packet) {
                        self.on_control(reply, now, &mut send);
                    }
                }
                DATA_CHANNEL => {
                    if let Ok(data) = LogData::decode(packet) {
                        self.on_data(&data);
                    }
                }
                _ => {}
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
                self.events.push_back(LogEvent::TocReady {
                    count: outcome.toc.len(),
                    from_cache: outcome.from_cache,
                    limits: outcome.limits,
                });
                self.toc = Some(outcome.toc);
                self.limits = outcome.limits;
                self.phase = Phase::Ready;
            }
            Some(Err(e)) => {
                self.phase = Phase::Failed;
                self.events.push_back(LogEvent::TocFailed(e));
            }
            None => {}
        }
    }

    fn on_control(&mut self, reply: LogControlReply, now: Timestamp, send: &mut Vec<Packet>) {
        if reply.command == CMD_RESET {
            if self.phase == Phase::Resetting && self.reset.take().is_some() {
                self.events.push_back(LogEvent::ResetDone);
                self.phase = Phase::FetchingToc;
                send.extend(self.fetcher.start(now).send);
            }
            return;
        }
        let id = reply.block;
        let Some(block) = self.blocks.get_mut(&id) else {
            return;
        };
        let matches = block
            .in_flight
            .as_ref()
            .is_some_and(|f| f.cmd.msg.command() == reply.command);
        if !matches {
            return;
        }
        let Some(done) = block.in_flight.take() else {
            return;
        };
        let errno = reply.errno;
        let mut remove = false;
        match (&done.cmd.msg, done.cmd.purpose) {
            (LogControl::DeleteBlock { .. }, Purpose::Rebuild) if errno == 0 || errno == ENOENT => {
            }
            (LogControl::DeleteBlock { .. }, Purpose::Cleanup) => remove = true,
            // A resent delete whose first try went through finds nothing to delete.
            (LogControl::DeleteBlock { .. }, Purpose::User) if errno == 0 || errno == ENOENT => {
                remove = true;
                self.events.push_back(LogEvent::BlockDeleted(id));
            }
            (msg, _) if errno != 0 => {
                let error = LogError::Remote {
                    command: msg.command(),
                    block: id,
                    errno,
                    meaning: errno_meaning(errno),
                };
                self.events
                    .push_back(LogEvent::BlockFailed { block: id, error });
                block.queue.clear();
                block.state = BlockState::Failed;
                match msg {
                    // The firmware keeps a half-built block allocated: free it. EEXIST means
                    // the id belongs to a block this client does not know; leave it alone.
                    LogControl::CreateBlock { .. } | LogControl::AppendBlock { .. }
                        if errno != EEXIST =>
                    {
                        block.queue.push_back(Cmd {
                            msg: LogControl::DeleteBlock { block: id },
                            purpose: Purpose::Cleanup,
                        });
                    }
                    LogControl::CreateBlock { .. } | LogControl::AppendBlock { .. } => {
                        remove = true;
                    }
                    _ => {}
                }
            }
            (LogControl::CreateBlock { .. } | LogControl::AppendBlock { .. }, _) => {
                let more = block
                    .queue
                    .front()
                    .is_some_and(|c| matches!(c.msg, LogControl::AppendBlock { .. }));
                if !more {
                    block.state = BlockState::Stopped;
                    self.events.push_back(LogEvent::BlockCreated(id));
                }
            }
            (LogControl::StartBlock { period_10ms, .. }, _) => {
                let period_ms = u16::from(*period_10ms) * 10;
                block.state = BlockState::Running(period_ms);
                self.events.push_back(LogEvent::BlockStarted {
                    block: id,
                    period_ms,
                });
            }
            (LogControl::StartBlockV2 { period_ms, .. }, _) => {
                block.state = BlockState::Running(*period_ms);
                self.events.push_back(LogEvent::BlockStarted {
                    block: id,
                    period_ms: *period_ms,
                });
            }
            (LogControl::StopBlock { .. }, _) => {
                block.state = BlockState::Stopped;
                self.events.push_back(LogEvent::BlockStopped(id));
            }
            _ => {}
        }
        if remove {
            self.blocks.remove(&id);
        } else {
            self.kick(id, now, send);
        }
    }

    fn on_data(&mut self, data: &LogData) {
        let Some(block) = self.blocks.get(&data.block()) else {
            return;
        };
        if !matches!(block.state, BlockState::Running(_) | BlockState::Stopped) {
            return;
        }
        let timestamp_ms = self.clock.unwrap(data.timestamp_ms());
        let mut r = Reader::new(data.values(), "log data values");
        let values: Result<Vec<_>, DecodeError> = block
            .vars
            .iter()
            .map(|v| LogValue::read(v.fetch, &mut r).map(|x| (v.name.clone(), x)))
            .collect();
        let event = match values.and_then(|v| r.finish().map(|()| v)) {
            Ok(values) => LogEvent::Data(LogRecord {
                block: data.block(),
                timestamp_ms,
                values,
            }),
            Err(error) => LogEvent::BadData {
                block: data.block(),
                error,
            },
        };
        self.events.push_back(event);
    }

    /// Resend what timed out; rebuild blocks whose create or append went unanswered; fail
    /// what used up its retries.
    pub fn poll(&mut self, now: Timestamp) -> Step {
        let mut send = self.fetcher.poll(now).send;
        self.check_fetcher();
        let RetryPolicy {
            timeout,
            max_retries,
        } = self.config.retry;
        if let Some((t, retries, packet)) = self.reset {
            if t + timeout <= now {
                if retries >= max_retries {
                    self.reset = None;
                    self.phase = Phase::Failed;
                    self.events
                        .push_back(LogEvent::ResetFailed(LogError::Timeout {
                            command: CMD_RESET,
                            block: 0,
                            retries,
                        }));
                } else {
                    self.reset = Some((now, retries + 1, packet));
                    send.push(packet);
                }
            }
        }
        let ids: Vec<u8> = self.blocks.keys().copied().collect();
        for id in ids {
            let Some(block) = self.blocks.get_mut(&id) else {
                continue;
            };
            let Some(f) = block.in_flight.as_mut() else {
                continue;
            };
            if f.sent + timeout > now {
                continue;
            }
            let rebuild = matches!(
                f.cmd.msg,
                LogControl::CreateBlock { .. } | LogControl::AppendBlock { .. }
            ) || f.cmd.purpose == Purpose::Rebuild;
            let used = if rebuild { block.rebuilds } else { f.retries };
            if used >= max_retries {
                // A failed rebuild is reported as the create it is retrying.
                let command = if rebuild {
                    CMD_CREATE_BLOCK_V2
                } else {
                    f.cmd.msg.command()
                };
                let error = LogError::Timeout {
                    command,
                    block: id,
                    retries: used,
                };
                let cleanup = f.cmd.purpose == Purpose::Cleanup;
                block.in_flight = None;
                block.queue.clear();
                if cleanup {
                    self.blocks.remove(&id);
                } else {
                    block.state = BlockState::Failed;
                    self.events
                        .push_back(LogEvent::BlockFailed { block: id, error });
                }
                continue;
            }
            if rebuild {
                block.rebuilds += 1;
                // Drop the rest of the build sequence and start it again from a delete.
                while block
                    .queue
                    .front()
                    .is_some_and(|c| matches!(c.msg, LogControl::AppendBlock { .. }))
                {
                    block.queue.pop_front();
                }
                let mut cmds = vec![Cmd {
                    msg: LogControl::DeleteBlock { block: id },
                    purpose: Purpose::Rebuild,
                }];
                cmds.extend(build_cmds(id, &block.vars));
                for c in cmds.into_iter().rev() {
                    block.queue.push_front(c);
                }
                if let Some(cmd) = block.queue.pop_front() {
                    let packet = cmd.msg.encode();
                    send.push(packet);
                    block.in_flight = Some(InFlight {
                        cmd,
                        packet,
                        sent: now,
                        retries: 0,
                    });
                }
            } else {
                f.sent = now;
                f.retries += 1;
                send.push(f.packet);
            }
        }
        Step {
            send,
            deadline: self.deadline(),
        }
    }
}

/// Resolve a block spec through `toc`: names to ids, fetch types, and the 26-byte check.
pub fn resolve(toc: &Toc, spec: &LogBlockSpec) -> Result<Vec<ResolvedVariable>, LogError> {
    if spec.variables.is_empty() {
        return Err(LogError::EmptyBlock);
    }
    let mut vars = Vec::with_capacity(spec.variables.len());
    for v in &spec.variables {
        let item = toc
            .find(&v.name)
            .ok_or_else(|| LogError::UnknownVariable(v.name.clone()))?;
        let toc_type =
            LogType::from_code(item.type_byte()).ok_or_else(|| LogError::UnsupportedType {
                name: v.name.clone(),
                type_byte: item.type_byte(),
            })?;
        vars.push(ResolvedVariable {
            name: v.name.clone(),
            id: item.id(),
            fetch: v.fetch.unwrap_or(toc_type),
        });
    }
    let bytes: usize = vars.iter().map(|v| v.fetch.size()).sum();
    if bytes > MAX_BLOCK_DATA {
        return Err(LogError::BlockTooLarge { bytes });
    }
    Ok(vars)
}

/// CREATE with the first [`MAX_OPS_PER_PACKET`] variables, then APPENDs.
fn build_cmds(id: u8, vars: &[ResolvedVariable]) -> Vec<Cmd> {
    let mut cmds = Vec::new();
    let mut chunks = vars.chunks(MAX_OPS_PER_PACKET);
    let mut first = true;
    loop {
        let chunk = chunks.next().unwrap_or(&[]);
        if chunk.is_empty() && !first {
            break;
        }
        let ops = LogOps(chunk.iter().map(|v| LogOp::toc(v.id, v.fetch)).collect());
        let msg = if first {
            LogControl::CreateBlock { block: id, ops }
        } else {
            LogControl::AppendBlock { block: id, ops }
        };
        cmds.push(Cmd {
            msg,
            purpose: Purpose::User,
        });
        first = false;
    }
    cmds
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::toc::testing::FakeTocServer;
    use crate::toc::{MemoryTocCache, NoTocCache, TocItem};
    use crate::toc::{TocReply, TocRequest};
    use proptest::prelude::*;
    use std::collections::HashMap;
    use std::time::Duration;

    /// f16 semantics computed independently in f64.
    fn f16_reference(h: u16) -> f64 {
        let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
        let e = i32::from((h >> 10) & 0x1F);
        let m = f64::from(h & 0x3FF);
        match e {
            0 => sign * m * 2f64.powi(-24),
            31 if m == 0.0 => sign * f64::INFINITY,
            31 => f64::NAN,
            _ => sign * (1.0 + m / 1024.0) * 2f64.powi(e - 15),
        }
    }

    #[test]
    fn f16_known_values() {
        assert_eq!(f16_to_f32(0x3C00), 1.0);
        assert_eq!(f16_to_f32(0xC000), -2.0);
        assert_eq!(f16_to_f32(0x7BFF), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x03FF), 1023.0 * 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x0400), 2f32.powi(-14));
        assert_eq!(f16_to_f32(0x7C00), f32::INFINITY);
        assert_eq!(f16_to_f32(0xFC00), f32::NEG_INFINITY);
        assert!(f16_to_f32(0x7E00).is_nan());
        assert!(f16_to_f32(0x8000).is_sign_negative() && f16_to_f32(0x8000) == 0.0);
        assert_eq!(f32_to_f16(65520.0), 0x7C00, "rounds up to infinity");
        assert_eq!(f32_to_f16(65519.0), 0x7BFF);
        assert_eq!(f32_to_f16(2f32.powi(-25)), 0x0000, "tie to even");
        assert_eq!(f32_to_f16(2f32.powi(-25) * 1.5), 0x0001);
        assert_eq!(f32_to_f16(1.0 + 2f32.powi(-11)), 0x3C00, "tie to even");
        assert_eq!(
            f32_to_f16(1.0 + 3.0 * 2f32.powi(-11)),
            0x3C02,
            "tie to even"
        );
        assert_eq!(f32_to_f16(1e-10), 0);
        assert!(f16_to_f32(f32_to_f16(f32::NAN)).is_nan());
    }

    #[test]
    fn f16_every_pattern() {
        for h in 0..=u16::MAX {
            let v = f16_to_f32(h);
            let r = f16_reference(h);
            if r.is_nan() {
                assert!(v.is_nan(), "{h:04x}");
                continue;
            }
            assert_eq!(f64::from(v), r, "{h:04x}");
            assert_eq!(f32_to_f16(v), h, "round trip {h:04x}");
        }
    }

    #[test]
    fn vectors_32_33() {
        let create = LogControl::CreateBlock {
            block: 1,
            ops: LogOps::new(vec![
                LogOp::toc(0x0123, LogType::F32),
                LogOp::toc(0x0004, LogType::F16),
            ])
            .unwrap(),
        };
        assert_eq!(
            create.encode().to_vec(),
            [0x5D, 0x06, 0x01, 0x77, 0x23, 0x01, 0x88, 0x04, 0x00]
        );
        let start = LogControl::StartBlock {
            block: 1,
            period_10ms: 10,
        };
        assert_eq!(start.encode().to_vec(), [0x5D, 0x03, 0x01, 0x0a]);
    }

    #[test]
    fn vectors_32_33_through_the_client() {
        // A TOC where stateEstimate.x is float id 0x0123 and pm.vbat is float id 4, as in
        // the cflib run that produced the vectors.
        let items = (0..0x0124u16)
            .map(|i| match i {
                4 => TocItem::new(i, 7, "pm", "vbat").unwrap(),
                0x0123 => TocItem::new(i, 7, "stateEstimate", "x").unwrap(),
                _ => TocItem::new(i, 1, "g", &format!("v{i}")).unwrap(),
            })
            .collect();
        let mut cf = FakeLog::new();
        cf.toc = FakeTocServer::new(5, items, 0x5EED);
        cf.vars = vec![(7, 1.0); 0x0124];
        cf.toc.limits = Some(LogLimits {
            max_blocks: 16,
            max_ops: 128,
        });
        let mut c = LogClient::new(LogClientConfig::default());
        let step = c.connect(Timestamp::ZERO);
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        assert!(c.is_ready());
        let spec = LogBlockSpec::new()
            .var("stateEstimate.x")
            .var_as("pm.vbat", LogType::F16);
        let (id, step) = c.create_block(&spec, Timestamp::ZERO).unwrap();
        assert_eq!(id, 1);
        assert_eq!(
            step.send.iter().map(Packet::to_vec).collect::<Vec<_>>(),
            [vec![0x5D, 0x06, 0x01, 0x77, 0x23, 0x01, 0x88, 0x04, 0x00]]
        );
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        assert_eq!(c.block_state(id), Some(BlockState::Stopped));
        let step = c.start_block(id, 100, Timestamp::ZERO).unwrap();
        assert_eq!(
            step.send.iter().map(Packet::to_vec).collect::<Vec<_>>(),
            [vec![0x5D, 0x03, 0x01, 0x0a]]
        );
    }

    #[test]
    fn golden_layouts() {
        let g = |m: LogControl| m.encode().to_vec();
        assert_eq!(g(LogControl::DeleteBlock { block: 3 }), [0x5D, 0x02, 0x03]);
        assert_eq!(g(LogControl::StopBlock { block: 3 }), [0x5D, 0x04, 0x03]);
        assert_eq!(g(LogControl::Reset), [0x5D, 0x05]);
        assert_eq!(
            g(LogControl::StartBlockV2 {
                block: 3,
                period_ms: 0x0105
            }),
            [0x5D, 0x08, 0x03, 0x05, 0x01]
        );
        assert_eq!(
            g(LogControl::AppendBlock {
                block: 2,
                ops: LogOps::new(vec![LogOp::toc(0x0201, LogType::U8)]).unwrap()
            }),
            [0x5D, 0x07, 0x02, 0x11, 0x01, 0x02]
        );
        let reply = LogControlReply {
            command: 6,
            block: 1,
            errno: E2BIG,
        };
        assert_eq!(reply.encode().to_vec(), [0x5D, 0x06, 0x01, 0x07]);
        let data = LogData::new(1, 0x123456, &[0xAA, 0xBB]).unwrap();
        assert_eq!(
            data.encode().to_vec(),
            [0x5E, 0x01, 0x56, 0x34, 0x12, 0xAA, 0xBB]
        );
        assert_eq!(
            LogTocRequest(TocRequest::GetInfo).encode().to_vec(),
            [0x5C, 0x03]
        );
        // Nine ops fill 29 bytes; a tenth cannot be built.
        assert!(LogOps::new(vec![LogOp::toc(0, LogType::U8); 10]).is_none());
        let nine = LogControl::CreateBlock {
            block: 0,
            ops: LogOps::new(vec![LogOp::toc(0, LogType::U8); 9]).unwrap(),
        };
        assert_eq!(nine.encode().data_len(), 29);
        assert!(LogData::new(0, 0, &[0; 27]).is_none());
    }

    #[test]
    fn decoders_reject_malformed() {
        let p = |ch, d: &[u8]| Packet::new(5, ch, d).unwrap();
        assert!(LogControl::decode(&p(1, &[6, 1, 0x77, 0x23])).is_err());
        assert!(LogControl::decode(&p(1, &[0x42])).is_err());
        assert!(LogControl::decode(&p(1, &[3, 1])).is_err());
        assert!(LogControlReply::decode(&p(1, &[3, 1, 0, 0])).is_err());
        assert!(LogData::decode(&p(2, &[1, 0, 0])).is_err());
        assert!(
            LogData::decode(&p(1, &[1, 0, 0, 0])).is_err(),
            "wrong channel"
        );
        assert!(
            LogTocReply::decode(&p(0, &[3, 0, 0, 0, 0, 0, 0])).is_err(),
            "no limits"
        );
    }

    #[test]
    fn describe() {
        let m = LogControl::StartBlock {
            block: 1,
            period_10ms: 10,
        };
        assert_eq!(m.kind(), "log_start_block");
        assert_eq!(
            m.fields(),
            [
                Field::new("block", Value::Int(1)),
                Field::with_unit("period", 0.1, "s")
            ]
        );
        let d = LogData::new(2, 1500, &[1]).unwrap();
        assert_eq!(d.fields()[1], Field::with_unit("timestamp", 1.5, "s"));
        assert_eq!(LogControl::Reset.fields(), []);
        assert_eq!(LogTocReply(TocReply::NoSuchItem).kind(), "log_toc_no_item");
    }

    #[test]
    fn decode_by_direction() {
        // `03 01 0a` is a START request one way and a reply with errno 10 the other.
        let p = Packet::new(5, 1, &[3, 1, 10]).unwrap();
        assert_eq!(decode_request(&p).unwrap().kind(), "log_start_block");
        let reply = decode_reply(&p).unwrap();
        assert_eq!(reply.kind(), "log_control_reply");
        assert_eq!(reply.fields()[2], Field::new("errno", Value::Int(10)));
        let d = LogData::new(1, 2, &[3]).unwrap().encode();
        assert_eq!(decode_reply(&d).unwrap().kind(), "log_data");
        let info = Packet::new(5, 0, &[3, 1, 0, 0, 0, 0, 0, 16, 128]).unwrap();
        assert_eq!(decode_reply(&info).unwrap().kind(), "log_toc_info");
    }

    #[test]
    fn unwrapper_crosses_wraps() {
        let mut u = Unwrapper::default();
        assert_eq!(u.unwrap(0xFF_FF00), 0xFF_FF00);
        assert_eq!(u.unwrap(0xFF_FFF0), 0xFF_FFF0);
        assert_eq!(u.unwrap(0x10), 0x100_0010);
        assert_eq!(u.unwrap(0x8000), 0x100_8000);
        // Many wraps, one sample every ~2 h.
        let mut t = 0x100_8000u64;
        for _ in 0..10 {
            t += 7_000_000;
            assert_eq!(u.unwrap((t & 0xFF_FFFF) as u32), t);
        }
        // An older sample goes before, without moving the line back.
        assert_eq!(u.unwrap(((t - 5) & 0xFF_FFFF) as u32), t - 5);
        assert_eq!(u.unwrap(((t + 1) & 0xFF_FFFF) as u32), t + 1);
    }

    #[test]
    fn resolve_checks() {
        let toc = Toc::new(vec![
            TocItem::new(0, 7, "stateEstimate", "x").unwrap(),
            TocItem::new(1, 0x27, "pm", "vbat").unwrap(),
            TocItem::new(2, 0x0F, "bad", "type").unwrap(),
        ]);
        let v = resolve(
            &toc,
            &LogBlockSpec::new()
                .var("stateEstimate.x")
                .var_as("pm.vbat", LogType::F16),
        )
        .unwrap();
        assert_eq!(v[1].fetch, LogType::F16);
        assert_eq!(v[0].fetch, LogType::F32);
        // Flag bits in the TOC type byte do not hide the type.
        assert_eq!(
            resolve(&toc, &LogBlockSpec::new().var("pm.vbat")).unwrap()[0].fetch,
            LogType::F32
        );
        assert_eq!(
            resolve(&toc, &LogBlockSpec::new().var("x.y")),
            Err(LogError::UnknownVariable("x.y".into()))
        );
        assert!(matches!(
            resolve(&toc, &LogBlockSpec::new().var("bad.type")),
            Err(LogError::UnsupportedType {
                type_byte: 0x0F,
                ..
            })
        ));
        let mut spec = LogBlockSpec::new();
        for _ in 0..6 {
            spec = spec.var("stateEstimate.x");
        }
        assert_eq!(resolve(&toc, &spec.clone()).unwrap().len(), 6);
        let spec = spec.var("stateEstimate.x");
        assert_eq!(
            resolve(&toc, &spec),
            Err(LogError::BlockTooLarge { bytes: 28 })
        );
        assert_eq!(
            resolve(&toc, &LogBlockSpec::new()),
            Err(LogError::EmptyBlock)
        );
    }

    // --- A fake Crazyflie log subsystem, answering per log.c ---

    struct FakeLog {
        toc: FakeTocServer,
        /// TOC type and current value (as f64) per id
        vars: Vec<(u8, f64)>,
        blocks: HashMap<u8, Vec<(u8, u16)>>,
        ops_used: usize,
        running: HashMap<u8, u16>,
        drop_control: usize,
        silent: bool,
        control_seen: Vec<LogControl>,
    }

    impl FakeLog {
        fn new() -> FakeLog {
            let names = [
                ("stateEstimate", "x", 7u8, 1.5f64),
                ("stateEstimate", "y", 7, -2.25),
                ("pm", "vbat", 7, 3.7),
                ("pm", "state", 4, -1.0),
                ("radio", "rssi", 1, 40.0),
                ("stabilizer", "thrust", 0x27, 30000.0),
                ("motor", "m1", 3, 65536.0),
                ("acc", "z", 5, -300.0),
            ];
            let items = names
                .iter()
                .enumerate()
                .map(|(i, (g, n, t, _))| TocItem::new(i as u16, *t, g, n).unwrap())
                .collect();
            let mut toc = FakeTocServer::new(5, items, 0xBEEF);
            toc.limits = Some(LogLimits {
                max_blocks: 16,
                max_ops: 128,
            });
            FakeLog {
                toc,
                vars: names.iter().map(|(_, _, t, v)| (*t, *v)).collect(),
                blocks: HashMap::new(),
                ops_used: 0,
                running: HashMap::new(),
                drop_control: 0,
                silent: false,
                control_seen: Vec::new(),
            }
        }

        fn append(&mut self, block: u8, ops: &LogOps) -> u8 {
            let Some(list) = self.blocks.get_mut(&block) else {
                return ENOENT;
            };
            for op in ops.as_slice() {
                let len: usize = list
                    .iter()
                    .map(|(t, _)| LogType::from_code(*t).map_or(0, LogType::size))
                    .sum();
                let Some(ty) = LogType::from_code(op.type_byte) else {
                    return ENOENT;
                };
                if len + ty.size() > MAX_BLOCK_DATA {
                    return E2BIG;
                }
                if self.ops_used >= 128 {
                    return ENOMEM;
                }
                if usize::from(op.id) >= self.vars.len() {
                    return ENOENT;
                }
                self.ops_used += 1;
                list.push((op.type_byte & 0x0F, op.id));
            }
            0
        }

        fn answer(&mut self, req: &Packet) -> Option<Packet> {
            if self.silent {
                return None;
            }
            match req.channel() {
                0 => self.toc.answer(req),
                CONTROL_CHANNEL => {
                    let d = req.data();
                    let (cmd, block) = (*d.first()?, d.get(1).copied().unwrap_or(0));
                    let errno = match LogControl::decode(req) {
                        Ok(msg) => {
                            self.control_seen.push(msg.clone());
                            match msg {
                                LogControl::CreateBlock { block, ops } => {
                                    if self.blocks.contains_key(&block) {
                                        EEXIST
                                    } else if self.blocks.len() >= 16 {
                                        ENOMEM
                                    } else {
                                        self.blocks.insert(block, Vec::new());
                                        self.append(block, &ops)
                                    }
                                }
                                LogControl::AppendBlock { block, ops } => self.append(block, &ops),
                                LogControl::DeleteBlock { block } => {
                                    match self.blocks.remove(&block) {
                                        Some(ops) => {
                                            self.ops_used -= ops.len();
                                            self.running.remove(&block);
                                            0
                                        }
                                        None => ENOENT,
                                    }
                                }
                                LogControl::StartBlock { block, period_10ms } => {
                                    self.start(block, u16::from(period_10ms) * 10)
                                }
                                LogControl::StartBlockV2 { block, period_ms } => {
                                    self.start(block, period_ms)
                                }
                                LogControl::StopBlock { block } => {
                                    if self.blocks.contains_key(&block) {
                                        self.running.remove(&block);
                                        0
                                    } else {
                                        ENOENT
                                    }
                                }
                                LogControl::Reset => {
                                    self.blocks.clear();
                                    self.running.clear();
                                    self.ops_used = 0;
                                    0
                                }
                            }
                        }
                        Err(_) => ENOEXEC,
                    };
                    if self.drop_control > 0 {
                        self.drop_control -= 1;
                        return None;
                    }
                    Some(
                        LogControlReply {
                            command: cmd,
                            block,
                            errno,
                        }
                        .encode(),
                    )
                }
                _ => None,
            }
        }

        fn start(&mut self, block: u8, period: u16) -> u8 {
            if self.blocks.contains_key(&block) {
                self.running.insert(block, period);
                0
            } else {
                ENOENT
            }
        }

        /// A sample of `block` as the firmware's `logRunBlock` builds it.
        fn sample(&self, block: u8, tick_ms: u32) -> Packet {
            let mut w = Writer::new();
            for &(fetch, id) in self.blocks.get(&block).unwrap() {
                let v = self.vars[id as usize].1;
                match LogType::from_code(fetch).unwrap() {
                    LogType::U8 => w.u8(v as u8),
                    LogType::U16 => w.u16(v as u16),
                    LogType::U32 => w.u32(v as u32),
                    LogType::I8 => w.u8(v as i8 as u8),
                    LogType::I16 => w.i16(v as i16),
                    LogType::I32 => w.i32(v as i32),
                    LogType::F32 => w.f32(v as f32),
                    LogType::F16 => w.u16(f32_to_f16(v as f32)),
                };
            }
            LogData::new(block, tick_ms, w.as_slice()).unwrap().encode()
        }
    }

    fn pump(
        c: &mut LogClient,
        cf: &mut FakeLog,
        step: Step,
        now: Timestamp,
        cache: &mut dyn TocCache,
    ) -> usize {
        let mut queue: VecDeque<Packet> = step.send.into();
        let mut sent = 0;
        while let Some(p) = queue.pop_front() {
            sent += 1;
            if let Some(reply) = cf.answer(&p) {
                queue.extend(c.handle(&reply, now, cache).send);
            }
        }
        sent
    }

    fn settle(c: &mut LogClient, cf: &mut FakeLog, mut now: Timestamp) -> Timestamp {
        for _ in 0..1000 {
            let Some(d) = c.deadline() else {
                return now;
            };
            now = d.max(now);
            let step = c.poll(now);
            pump(c, cf, step, now, &mut NoTocCache);
        }
        panic!("client never settled");
    }

    fn events(c: &mut LogClient) -> Vec<LogEvent> {
        std::iter::from_fn(|| c.poll_event()).collect()
    }

    fn connected(cf: &mut FakeLog) -> LogClient {
        let mut c = LogClient::new(LogClientConfig::default());
        let step = c.connect(Timestamp::ZERO);
        assert_eq!(step.send, vec![LogControl::Reset.encode()]);
        pump(&mut c, cf, step, Timestamp::ZERO, &mut NoTocCache);
        assert_eq!(
            events(&mut c),
            [
                LogEvent::ResetDone,
                LogEvent::TocReady {
                    count: 8,
                    from_cache: false,
                    limits: Some(LogLimits {
                        max_blocks: 16,
                        max_ops: 128
                    })
                }
            ]
        );
        assert!(c.is_ready());
        c
    }

    #[test]
    fn full_run_create_start_data_stop_delete() {
        let mut cf = FakeLog::new();
        // A block left running by an earlier connection is cleared by the reset.
        cf.blocks.insert(9, vec![(7, 0)]);
        cf.running.insert(9, 10);
        let mut c = connected(&mut cf);
        assert!(cf.blocks.is_empty());
        let now = Timestamp::from_millis(1);
        let spec = LogBlockSpec::new()
            .var("stateEstimate.x")
            .var_as("pm.vbat", LogType::F16)
            .var("pm.state")
            .var("stabilizer.thrust");
        let (id, step) = c.create_block(&spec, now).unwrap();
        assert_eq!(id, 1);
        assert_eq!(
            step.send[0].to_vec(),
            [
                0x5D, 0x06, 0x01, 0x77, 0x00, 0x00, 0x88, 0x02, 0x00, 0x44, 0x03, 0x00, 0x77, 0x05,
                0x00
            ]
        );
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(events(&mut c), [LogEvent::BlockCreated(1)]);
        assert_eq!(c.block_state(1), Some(BlockState::Stopped));

        let step = c.start_block(1, 100, now).unwrap();
        assert_eq!(step.send[0].to_vec(), [0x5D, 0x03, 0x01, 0x0a]);
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(
            events(&mut c),
            [LogEvent::BlockStarted {
                block: 1,
                period_ms: 100
            }]
        );
        assert_eq!(cf.running.get(&1), Some(&100));

        for tick in [0xFF_FFF0u32, 0x5A] {
            let sample = cf.sample(1, tick);
            c.handle(&sample, now, &mut NoTocCache);
        }
        let ev = events(&mut c);
        let expected_values = vec![
            ("stateEstimate.x".to_string(), LogValue::F32(1.5)),
            (
                "pm.vbat".to_string(),
                LogValue::F16(f16_to_f32(f32_to_f16(3.7))),
            ),
            ("pm.state".to_string(), LogValue::I8(-1)),
            ("stabilizer.thrust".to_string(), LogValue::F32(30000.0)),
        ];
        assert_eq!(
            ev,
            [
                LogEvent::Data(LogRecord {
                    block: 1,
                    timestamp_ms: 0xFF_FFF0,
                    values: expected_values.clone()
                }),
                LogEvent::Data(LogRecord {
                    block: 1,
                    timestamp_ms: 0x100_005A,
                    values: expected_values
                }),
            ]
        );

        let step = c.stop_block(1, now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(events(&mut c), [LogEvent::BlockStopped(1)]);
        assert!(cf.running.is_empty());
        let step = c.delete_block(1, now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        assert_eq!(events(&mut c), [LogEvent::BlockDeleted(1)]);
        assert!(cf.blocks.is_empty());
        assert_eq!(c.block_state(1), None);
        assert_eq!(c.deadline(), None);
    }

    #[test]
    fn many_variables_use_append_and_queue_start() {
        let mut cf = FakeLog::new();
        let mut c = connected(&mut cf);
        let now = Timestamp::ZERO;
        let mut spec = LogBlockSpec::new();
        for _ in 0..20 {
            spec = spec.var("radio.rssi");
        }
        let (id, step) = c.create_block(&spec, now).unwrap();
        let start = c.start_block(id, 15, now).unwrap();
        assert!(start.send.is_empty(), "start waits for the create sequence");
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        let kinds: Vec<u8> = cf.control_seen.iter().map(LogControl::command).collect();
        assert_eq!(kinds, [5, 6, 7, 7, 8], "reset, create, 2 appends, start v2");
        assert_eq!(cf.blocks[&id].len(), 20);
        assert_eq!(
            events(&mut c),
            [
                LogEvent::BlockCreated(id),
                LogEvent::BlockStarted {
                    block: id,
                    period_ms: 15
                }
            ]
        );
        assert_eq!(cf.running[&id], 15);
        assert_eq!(c.block_state(id), Some(BlockState::Running(15)));
    }

    #[test]
    fn local_refusals() {
        let mut cf = FakeLog::new();
        let mut c = LogClient::new(LogClientConfig::default());
        let spec = LogBlockSpec::new().var("pm.vbat");
        assert_eq!(
            c.create_block(&spec, Timestamp::ZERO).unwrap_err(),
            LogError::TocNotReady
        );
        let step = c.connect(Timestamp::ZERO);
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        let mut big = LogBlockSpec::new();
        for _ in 0..7 {
            big = big.var("pm.vbat");
        }
        assert_eq!(
            c.create_block(&big, Timestamp::ZERO).unwrap_err(),
            LogError::BlockTooLarge { bytes: 28 }
        );
        assert_eq!(
            c.start_block(4, 100, Timestamp::ZERO).unwrap_err(),
            LogError::UnknownBlock(4)
        );
        let (id, _) = c.create_block(&spec, Timestamp::ZERO).unwrap();
        assert_eq!(
            c.start_block(id, 0, Timestamp::ZERO).unwrap_err(),
            LogError::ZeroPeriod
        );
        for _ in 1..16 {
            c.create_block(&spec, Timestamp::ZERO).unwrap();
        }
        assert_eq!(
            c.create_block(&spec, Timestamp::ZERO).unwrap_err(),
            LogError::TooManyBlocks { max: 16 }
        );
    }

    #[test]
    fn remote_error_surfaces_and_half_block_is_freed() {
        let mut cf = FakeLog::new();
        let mut c = connected(&mut cf);
        let now = Timestamp::ZERO;
        // Fill the firmware's op table from another client so our append runs out of memory.
        cf.ops_used = 125;
        let mut spec = LogBlockSpec::new();
        for _ in 0..5 {
            spec = spec.var("radio.rssi");
        }
        let (id, step) = c.create_block(&spec, now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        let ev = events(&mut c);
        assert_eq!(
            ev,
            [LogEvent::BlockFailed {
                block: id,
                error: LogError::Remote {
                    command: CMD_CREATE_BLOCK_V2,
                    block: id,
                    errno: ENOMEM,
                    meaning: "ENOMEM: out of blocks or variables"
                }
            }]
        );
        assert!(cf.blocks.is_empty(), "client deleted the half-built block");
        assert_eq!(c.block_state(id), None);
        assert_eq!(cf.ops_used, 125);
    }

    #[test]
    fn eexist_from_a_foreign_block() {
        let mut cf = FakeLog::new();
        let mut c = connected(&mut cf);
        cf.blocks.insert(1, vec![]);
        let (id, step) = c
            .create_block(&LogBlockSpec::new().var("pm.vbat"), Timestamp::ZERO)
            .unwrap();
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        assert!(matches!(
            events(&mut c).as_slice(),
            [LogEvent::BlockFailed {
                error: LogError::Remote { errno: EEXIST, .. },
                ..
            }]
        ));
        assert!(
            cf.blocks.contains_key(&id),
            "someone else's block is left alone"
        );
        assert_eq!(c.block_state(id), None);
    }

    #[test]
    fn lost_create_reply_rebuilds_without_duplicates() {
        let mut cf = FakeLog::new();
        let mut c = connected(&mut cf);
        let now = Timestamp::ZERO;
        let mut spec = LogBlockSpec::new();
        for _ in 0..12 {
            spec = spec.var("radio.rssi");
        }
        let (id, step) = c.create_block(&spec, now).unwrap();
        // Lose the create's reply: the create was applied, so a plain resend would get
        // EEXIST and a resent append would add its variables twice.
        cf.drop_control = 1;
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        let end = settle(&mut c, &mut cf, now);
        assert_eq!(end, Timestamp::from_millis(250));
        assert_eq!(events(&mut c), [LogEvent::BlockCreated(id)]);
        assert_eq!(cf.blocks[&id].len(), 12, "no variable added twice");
        let kinds: Vec<u8> = cf.control_seen.iter().map(LogControl::command).collect();
        assert_eq!(kinds, [5, 6, 2, 6, 7]);
    }

    #[test]
    fn lost_start_reply_is_resent_then_times_out() {
        let mut cf = FakeLog::new();
        let mut c = connected(&mut cf);
        let now = Timestamp::ZERO;
        let (id, step) = c
            .create_block(&LogBlockSpec::new().var("acc.z"), now)
            .unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        events(&mut c);
        cf.drop_control = 1;
        let step = c.start_block(id, 50, now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        settle(&mut c, &mut cf, now);
        assert_eq!(
            events(&mut c),
            [LogEvent::BlockStarted {
                block: id,
                period_ms: 50
            }]
        );
        cf.silent = true;
        let step = c.stop_block(id, now).unwrap();
        pump(&mut c, &mut cf, step, now, &mut NoTocCache);
        settle(&mut c, &mut cf, now);
        assert_eq!(
            events(&mut c),
            [LogEvent::BlockFailed {
                block: id,
                error: LogError::Timeout {
                    command: CMD_STOP_BLOCK,
                    block: id,
                    retries: 5
                }
            }]
        );
        assert_eq!(c.block_state(id), Some(BlockState::Failed));
    }

    #[test]
    fn reset_timeout_and_cache_hit() {
        let mut cf = FakeLog::new();
        cf.silent = true;
        let mut c = LogClient::new(LogClientConfig {
            retry: RetryPolicy {
                timeout: Duration::from_millis(20),
                max_retries: 1,
            },
            ..Default::default()
        });
        let step = c.connect(Timestamp::ZERO);
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        settle(&mut c, &mut cf, Timestamp::ZERO);
        assert_eq!(
            events(&mut c),
            [LogEvent::ResetFailed(LogError::Timeout {
                command: CMD_RESET,
                block: 0,
                retries: 1
            })]
        );

        let mut cache = MemoryTocCache::new();
        let mut cf = FakeLog::new();
        let mut c = LogClient::new(LogClientConfig::default());
        let step = c.connect(Timestamp::ZERO);
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut cache);
        let mut cf2 = FakeLog::new();
        let mut c2 = LogClient::new(LogClientConfig::default());
        let step = c2.connect(Timestamp::ZERO);
        let sent = pump(&mut c2, &mut cf2, step, Timestamp::ZERO, &mut cache);
        assert_eq!(sent, 2, "reset and info only");
        assert_eq!(cf2.toc.item_requests, 0);
        assert!(matches!(
            events(&mut c2).as_slice(),
            [
                LogEvent::ResetDone,
                LogEvent::TocReady {
                    from_cache: true,
                    ..
                }
            ]
        ));
        assert_eq!(c2.toc(), c.toc());
    }

    #[test]
    fn silent_create_gives_up_after_bounded_rebuilds() {
        let mut cf = FakeLog::new();
        let mut c = connected(&mut cf);
        cf.silent = true;
        let (id, step) = c
            .create_block(&LogBlockSpec::new().var("pm.vbat"), Timestamp::ZERO)
            .unwrap();
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        let end = settle(&mut c, &mut cf, Timestamp::ZERO);
        assert_eq!(end, Timestamp::from_millis(6 * 250));
        assert_eq!(
            events(&mut c),
            [LogEvent::BlockFailed {
                block: id,
                error: LogError::Timeout {
                    command: CMD_CREATE_BLOCK_V2,
                    block: id,
                    retries: 5
                }
            }]
        );
        assert_eq!(c.deadline(), None);
    }

    #[test]
    fn unknown_command_reply_is_enoexec() {
        // The firmware answers any control byte it does not know with ENOEXEC.
        let mut cf = FakeLog::new();
        let reply = cf.answer(&Packet::new(5, 1, &[0x42, 3]).unwrap()).unwrap();
        assert_eq!(
            LogControlReply::decode(&reply).unwrap(),
            LogControlReply {
                command: 0x42,
                block: 3,
                errno: ENOEXEC
            }
        );
    }

    #[test]
    fn bad_data_is_reported() {
        let mut cf = FakeLog::new();
        let mut c = connected(&mut cf);
        let (id, step) = c
            .create_block(&LogBlockSpec::new().var("motor.m1"), Timestamp::ZERO)
            .unwrap();
        pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
        events(&mut c);
        let short = LogData::new(id, 5, &[1, 2]).unwrap().encode();
        c.handle(&short, Timestamp::ZERO, &mut NoTocCache);
        assert!(matches!(
            events(&mut c).as_slice(),
            [LogEvent::BadData {
                error: DecodeError::Truncated { .. },
                ..
            }]
        ));
        let unknown = LogData::new(77, 5, &[]).unwrap().encode();
        c.handle(&unknown, Timestamp::ZERO, &mut NoTocCache);
        assert!(events(&mut c).is_empty());
        let ok = cf.sample(id, 9);
        c.handle(&ok, Timestamp::ZERO, &mut NoTocCache);
        assert!(matches!(
            events(&mut c).as_slice(),
            [LogEvent::Data(LogRecord { values, .. })] if values[0].1 == LogValue::U32(65536)
        ));
    }

    fn op_strategy() -> impl Strategy<Value = LogOp> {
        (any::<u8>(), any::<u16>()).prop_map(|(type_byte, id)| LogOp { type_byte, id })
    }

    proptest! {
        #[test]
        fn decoders_never_panic(ch in 0u8..4, data in proptest::collection::vec(any::<u8>(), 0..=30)) {
            let p = Packet::new(5, ch, &data).unwrap();
            let _ = LogTocRequest::decode(&p);
            let _ = LogTocReply::decode(&p);
            let _ = LogControl::decode(&p);
            let _ = LogControlReply::decode(&p);
            let _ = LogData::decode(&p);
            let _ = decode_request(&p);
            let _ = decode_reply(&p);
            let mut r = Reader::new(&data, "t");
            for code in 1..=8 {
                let _ = LogValue::read(LogType::from_code(code).unwrap(), &mut r);
            }
            let mut cf = FakeLog::new();
            let mut c = connected(&mut cf);
            let (_, step) = c.create_block(&LogBlockSpec::new().var("pm.vbat"), Timestamp::ZERO).unwrap();
            pump(&mut c, &mut cf, step, Timestamp::ZERO, &mut NoTocCache);
            c.handle(&p, Timestamp::ZERO, &mut NoTocCache);
        }

        #[test]
        fn round_trips(block in any::<u8>(), p8 in any::<u8>(), p16 in any::<u16>(),
                       ops in proptest::collection::vec(op_strategy(), 0..=9),
                       cmd in any::<u8>(), errno in any::<u8>(), ts in 0u32..(1 << 24),
                       values in proptest::collection::vec(any::<u8>(), 0..=26)) {
            let ops = LogOps::new(ops).unwrap();
            for m in [
                LogControl::CreateBlock { block, ops: ops.clone() },
                LogControl::AppendBlock { block, ops },
                LogControl::DeleteBlock { block },
                LogControl::StartBlock { block, period_10ms: p8 },
                LogControl::StartBlockV2 { block, period_ms: p16 },
                LogControl::StopBlock { block },
                LogControl::Reset,
            ] {
                prop_assert_eq!(LogControl::decode(&m.encode()).unwrap(), m);
            }
            for t in [TocRequest::GetInfo, TocRequest::GetItem { id: p16 }] {
                prop_assert_eq!(LogTocRequest::decode(&LogTocRequest(t).encode()).unwrap(), LogTocRequest(t));
            }
            let info = LogTocReply(TocReply::Info {
                info: crate::toc::TocInfo { count: p16, crc32: u32::from(p16) * 3 },
                limits: Some(LogLimits { max_blocks: block, max_ops: p8 }),
            });
            prop_assert_eq!(LogTocReply::decode(&info.encode()).unwrap(), info);
            let item = LogTocReply(TocReply::Item(TocItem::new(p16, cmd, "grp", "name").unwrap()));
            prop_assert_eq!(LogTocReply::decode(&item.encode()).unwrap(), item);
            let r = LogControlReply { command: cmd, block, errno };
            prop_assert_eq!(LogControlReply::decode(&r.encode()).unwrap(), r);
            let d = LogData::new(block, ts, &values).unwrap();
            prop_assert_eq!(LogData::decode(&d.encode()).unwrap(), d);
        }

        #[test]
        fn f32_to_f16_is_nearest(v in any::<f32>()) {
            let h = f32_to_f16(v);
            let back = f16_to_f32(h);
            if v.is_nan() {
                prop_assert!(back.is_nan());
            } else if v.abs() < 65520.0 {
                // No other half is closer than the one chosen.
                let err = (f64::from(back) - f64::from(v)).abs();
                for n in [h.wrapping_add(1), h.wrapping_sub(1)] {
                    let o = f64::from(f16_to_f32(n));
                    if o.is_finite() && o.signum() == f64::from(back).signum() {
                        prop_assert!((o - f64::from(v)).abs() >= err);
                    }
                }
            } else {
                prop_assert!(back.is_infinite());
            }
        }
    }
}
