//! The logging subsystem as the firmware serves it (port 5): TOC v2 with CRC and limits,
//! log blocks (create, append, delete, start, stop, reset) and data packets.
//!
//! Behaviour follows crazyflie-firmware: src/modules/src/log.c:
//!
//! * GET_INFO_V2 answers count, CRC and the limits 16 blocks / 128 operations.
//! * CREATE answers EEXIST for a block id in use, ENOMEM when all 16 blocks or all 128
//!   operations are taken; CREATE and APPEND answer ENOENT for an unknown variable id and
//!   E2BIG when the block's values would exceed 26 bytes; APPEND, START, STOP and DELETE
//!   answer ENOENT for an unknown block.
//! * START takes a period in units of 10 ms (cflib), START_V2 in ms; period 0 sends one
//!   sample. RESET deletes every block (its reply's block byte is stale in the firmware; 0 here).
//! * A data packet is `block, timestamp u24 (ms since boot, wrapping), values`; each value
//!   is converted from the variable's type to the type asked for in the block (integers by
//!   truncation toward zero, saturating; FP16 by rounding).
//!
//! The CRC has the same caveat as the parameter TOC ([`crate::params`]).

use streamline_crtp::log::{
    CMD_RESET, E2BIG, EEXIST, ENOENT, ENOMEM, LogControl, LogControlReply, LogData, LogTocReply,
    LogTocRequest, LogType, MAX_BLOCK_DATA, f32_to_f16,
};
use streamline_crtp::toc::{LogLimits, TocInfo, TocItem, TocReply, TocRequest};
use streamline_crtp::{Command, Packet};

use crate::params::toc_crc;

/// Most log blocks at once (`LOG_MAX_BLOCKS`).
pub const MAX_BLOCKS: usize = 16;
/// Most variables over all blocks (`LOG_MAX_OPS`).
pub const MAX_OPS: usize = 128;

/// One log variable of the simulated firmware.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LogDef {
    /// Group, e.g. `stateEstimate`.
    pub group: &'static str,
    /// Name within the group, e.g. `x`.
    pub name: &'static str,
    /// Storage type.
    pub ty: LogType,
    /// Declared with `LOG_ADD_CORE` in the firmware (documentation only: the TOC item carries
    /// the type code without flags).
    pub core: bool,
}

/// Ids of the log variables, in TOC order; values are produced by the agent per id.
pub mod var {
    /// `stateEstimate.x`, m, world frame (estimate).
    pub const EST_X: u16 = 0;
    /// `stateEstimate.y`, m.
    pub const EST_Y: u16 = 1;
    /// `stateEstimate.z`, m.
    pub const EST_Z: u16 = 2;
    /// `stateEstimate.vx`, m/s, world frame.
    pub const EST_VX: u16 = 3;
    /// `stateEstimate.vy`, m/s.
    pub const EST_VY: u16 = 4;
    /// `stateEstimate.vz`, m/s.
    pub const EST_VZ: u16 = 5;
    /// `stateEstimate.roll`, deg.
    pub const EST_ROLL: u16 = 6;
    /// `stateEstimate.pitch`, deg.
    pub const EST_PITCH: u16 = 7;
    /// `stateEstimate.yaw`, deg.
    pub const EST_YAW: u16 = 8;
    /// `stabilizer.roll`, deg.
    pub const STAB_ROLL: u16 = 9;
    /// `stabilizer.pitch`, deg.
    pub const STAB_PITCH: u16 = 10;
    /// `stabilizer.yaw`, deg.
    pub const STAB_YAW: u16 = 11;
    /// `stabilizer.thrust`, raw 0..65535.
    pub const STAB_THRUST: u16 = 12;
    /// `pm.vbat`, V.
    pub const PM_VBAT: u16 = 13;
    /// `pm.vbatMV`, mV.
    pub const PM_VBAT_MV: u16 = 14;
    /// `pm.state`: 0 battery, 1 charging, 2 charged, 3 low power, 4 shut down.
    pub const PM_STATE: u16 = 15;
    /// `pm.batteryLevel`, percent.
    pub const PM_LEVEL: u16 = 16;
    /// `supervisor.info`, the supervisor bitfield.
    pub const SUPERVISOR_INFO: u16 = 17;
    /// `radio.rssi`, -dBm.
    pub const RADIO_RSSI: u16 = 18;
    /// `radio.isConnected`, 0/1.
    pub const RADIO_CONNECTED: u16 = 19;
    /// `ctrltarget.x`, m.
    pub const TARGET_X: u16 = 20;
    /// `ctrltarget.y`, m.
    pub const TARGET_Y: u16 = 21;
    /// `ctrltarget.z`, m.
    pub const TARGET_Z: u16 = 22;
    /// `ctrltarget.yaw`, deg.
    pub const TARGET_YAW: u16 = 23;
    /// `sys.canfly`, 0/1.
    pub const SYS_CANFLY: u16 = 24;
    /// `sys.isFlying`, 0/1.
    pub const SYS_IS_FLYING: u16 = 25;
    /// `sys.isTumbled`, 0/1.
    pub const SYS_IS_TUMBLED: u16 = 26;
    /// `kalman.statePX`, m/s, body frame (the EKF's velocity state).
    pub const KALMAN_PX: u16 = 27;
    /// `kalman.statePY`, m/s, body frame.
    pub const KALMAN_PY: u16 = 28;
    /// `kalman.statePZ`, m/s, body frame.
    pub const KALMAN_PZ: u16 = 29;
    /// `gyro.x`, deg/s, body frame.
    pub const GYRO_X: u16 = 30;
    /// `gyro.y`, deg/s.
    pub const GYRO_Y: u16 = 31;
    /// `gyro.z`, deg/s.
    pub const GYRO_Z: u16 = 32;
    /// Number of variables.
    pub const COUNT: usize = 33;
}

/// The simulated firmware's log variables (names and types from crazyflie-firmware:
/// src/modules/src/estimator.c / stabilizer.c (`stateEstimate`, `stabilizer`, `ctrltarget`),
/// src/hal/src/pm_stm32f4.c (`pm`), src/modules/src/supervisor.c (`supervisor.info`, `sys`),
/// src/hal/src/radiolink.c (`radio`), kalman_core.c (`kalman.state*`), sensors (`gyro`)).
/// Together they cover Crazyswarm2's default `pose`, `status` and `odom` log topics
/// (crazyswarm2: crazyflie/scripts/crazyflie_server.py).
pub fn crazyflie_log_vars() -> Vec<LogDef> {
    use LogType::{F32, I8, U8, U16};
    let d = |group, name, ty, core| LogDef {
        group,
        name,
        ty,
        core,
    };
    vec![
        d("stateEstimate", "x", F32, true),
        d("stateEstimate", "y", F32, true),
        d("stateEstimate", "z", F32, true),
        d("stateEstimate", "vx", F32, true),
        d("stateEstimate", "vy", F32, true),
        d("stateEstimate", "vz", F32, true),
        d("stateEstimate", "roll", F32, true),
        d("stateEstimate", "pitch", F32, true),
        d("stateEstimate", "yaw", F32, true),
        d("stabilizer", "roll", F32, true),
        d("stabilizer", "pitch", F32, true),
        d("stabilizer", "yaw", F32, true),
        d("stabilizer", "thrust", F32, true),
        d("pm", "vbat", F32, true),
        d("pm", "vbatMV", U16, false),
        d("pm", "state", I8, true),
        d("pm", "batteryLevel", U8, true),
        d("supervisor", "info", U16, false),
        d("radio", "rssi", U8, true),
        d("radio", "isConnected", U8, true),
        d("ctrltarget", "x", F32, true),
        d("ctrltarget", "y", F32, true),
        d("ctrltarget", "z", F32, true),
        d("ctrltarget", "yaw", F32, true),
        d("sys", "canfly", U8, true),
        d("sys", "isFlying", U8, true),
        d("sys", "isTumbled", U8, true),
        d("kalman", "statePX", F32, false),
        d("kalman", "statePY", F32, false),
        d("kalman", "statePZ", F32, false),
        d("gyro", "x", F32, true),
        d("gyro", "y", F32, true),
        d("gyro", "z", F32, true),
    ]
}

#[derive(Debug, Clone)]
struct Block {
    id: u8,
    /// (variable id, type sent)
    ops: Vec<(u16, LogType)>,
    /// ms; 0 = not running
    period_ms: u32,
    running: bool,
    next_due_ms: u64,
}

impl Block {
    fn data_len(&self) -> usize {
        self.ops.iter().map(|(_, t)| t.size()).sum()
    }
}

/// The log subsystem of one simulated Crazyflie.
#[derive(Debug, Clone)]
pub struct LogServer {
    defs: Vec<LogDef>,
    items: Vec<TocItem>,
    crc: u32,
    blocks: Vec<Block>,
    /// A one-shot sample requested by START with period 0.
    single_shots: Vec<u8>,
}

impl LogServer {
    /// A log server over `defs` (ids are positions; names too long for a TOC item are left
    /// out).
    pub fn new(defs: Vec<LogDef>) -> LogServer {
        let mut kept = Vec::new();
        let mut items = Vec::new();
        for d in defs {
            let id = items.len() as u16;
            // The type code alone: cflib 0.1.34 looks the whole byte up in its type table
            // (cflib: crazyflie/log.py `LogTocElement`) and fails on flag bits.
            if let Ok(it) = TocItem::new(id, d.ty.code(), d.group, d.name) {
                items.push(it);
                kept.push(d);
            }
        }
        let crc = toc_crc(&items);
        LogServer {
            defs: kept,
            items,
            crc,
            blocks: Vec::new(),
            single_shots: Vec::new(),
        }
    }

    /// The TOC items in id order.
    pub fn items(&self) -> &[TocItem] {
        &self.items
    }

    /// The TOC CRC.
    pub fn crc(&self) -> u32 {
        self.crc
    }

    /// Blocks that exist.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Blocks that are running.
    pub fn running_blocks(&self) -> usize {
        self.blocks.iter().filter(|b| b.running).count()
    }

    fn ops_total(&self) -> usize {
        self.blocks.iter().map(|b| b.ops.len()).sum()
    }

    /// Answer one port-5 request from the host at `now_ms` (ms since boot).
    pub fn handle(&mut self, packet: &Packet, now_ms: u64) -> Option<Packet> {
        match packet.channel() {
            0 => self.toc(packet),
            1 => self.control(packet, now_ms),
            _ => None,
        }
    }

    fn toc(&self, packet: &Packet) -> Option<Packet> {
        let LogTocRequest(req) = LogTocRequest::decode(packet).ok()?;
        let reply = match req {
            TocRequest::GetInfo => TocReply::Info {
                info: TocInfo {
                    count: self.items.len() as u16,
                    crc32: self.crc,
                },
                limits: Some(LogLimits {
                    max_blocks: MAX_BLOCKS as u8,
                    max_ops: MAX_OPS as u8,
                }),
            },
            TocRequest::GetItem { id } => match self.items.get(usize::from(id)) {
                Some(it) => TocReply::Item(it.clone()),
                None => TocReply::NoSuchItem,
            },
        };
        Some(LogTocReply(reply).encode())
    }

    fn control(&mut self, packet: &Packet, now_ms: u64) -> Option<Packet> {
        let cmd = LogControl::decode(packet).ok()?;
        let command = cmd.command();
        let block = cmd.block().unwrap_or(0);
        let errno = match cmd {
            LogControl::CreateBlock { block, ops } => {
                if self.blocks.iter().any(|b| b.id == block) {
                    EEXIST
                } else if self.blocks.len() >= MAX_BLOCKS {
                    ENOMEM
                } else {
                    self.blocks.push(Block {
                        id: block,
                        ops: Vec::new(),
                        period_ms: 0,
                        running: false,
                        next_due_ms: 0,
                    });
                    self.append(block, ops.as_slice())
                }
            }
            LogControl::AppendBlock { block, ops } => self.append(block, ops.as_slice()),
            LogControl::DeleteBlock { block } => match self.index(block) {
                Some(i) => {
                    self.blocks.remove(i);
                    0
                }
                None => ENOENT,
            },
            LogControl::StartBlock { block, period_10ms } => {
                self.start(block, u32::from(period_10ms) * 10, now_ms)
            }
            LogControl::StartBlockV2 { block, period_ms } => {
                self.start(block, u32::from(period_ms), now_ms)
            }
            LogControl::StopBlock { block } => match self.index(block) {
                Some(i) => {
                    self.blocks[i].running = false;
                    0
                }
                None => ENOENT,
            },
            LogControl::Reset => {
                self.blocks.clear();
                self.single_shots.clear();
                0
            }
        };
        let block = if command == CMD_RESET { 0 } else { block };
        Some(
            LogControlReply {
                command,
                block,
                errno,
            }
            .encode(),
        )
    }

    fn index(&self, block: u8) -> Option<usize> {
        self.blocks.iter().position(|b| b.id == block)
    }

    fn append(&mut self, block: u8, ops: &[streamline_crtp::log::LogOp]) -> u8 {
        let Some(i) = self.index(block) else {
            return ENOENT;
        };
        for (total, op) in (self.ops_total()..).zip(ops.iter()) {
            if total >= MAX_OPS {
                return ENOMEM;
            }
            if usize::from(op.id) >= self.defs.len() {
                return ENOENT;
            }
            let Some(ty) = LogType::from_code(op.type_byte & 0x0F) else {
                return ENOENT;
            };
            if self.blocks[i].data_len() + ty.size() > MAX_BLOCK_DATA {
                return E2BIG;
            }
            self.blocks[i].ops.push((op.id, ty));
        }
        0
    }

    fn start(&mut self, block: u8, period_ms: u32, now_ms: u64) -> u8 {
        let Some(i) = self.index(block) else {
            return ENOENT;
        };
        let b = &mut self.blocks[i];
        if period_ms == 0 {
            b.running = false;
            self.single_shots.push(block);
        } else {
            b.period_ms = period_ms;
            b.running = true;
            b.next_due_ms = now_ms + u64::from(period_ms);
        }
        0
    }

    /// Earliest time (ms since boot) a data packet is due, if any block runs.
    pub fn next_due_ms(&self) -> Option<u64> {
        if !self.single_shots.is_empty() {
            return Some(0);
        }
        self.blocks
            .iter()
            .filter(|b| b.running)
            .map(|b| b.next_due_ms)
            .min()
    }

    /// Emit the data packets due at `now_ms`, reading variable values through `value`, and
    /// hand each to `out`.
    pub fn poll(&mut self, now_ms: u64, value: &dyn Fn(u16) -> f64, out: &mut dyn FnMut(Packet)) {
        let shots = std::mem::take(&mut self.single_shots);
        for id in shots {
            if let Some(i) = self.index(id) {
                out(sample(&self.blocks[i], now_ms, value));
            }
        }
        for b in self.blocks.iter_mut().filter(|b| b.running) {
            if now_ms >= b.next_due_ms {
                out(sample(b, now_ms, value));
                b.next_due_ms += u64::from(b.period_ms.max(1));
                if b.next_due_ms <= now_ms {
                    // Fell behind (e.g. a long step): skip, as a timer would.
                    b.next_due_ms = now_ms + u64::from(b.period_ms.max(1));
                }
            }
        }
    }
}

fn sample(b: &Block, now_ms: u64, value: &dyn Fn(u16) -> f64) -> Packet {
    let mut buf = [0u8; MAX_BLOCK_DATA];
    let mut n = 0;
    for &(id, ty) in &b.ops {
        let v = value(id);
        let mut tmp = [0u8; 4];
        let len = encode_value(v, ty, &mut tmp);
        if let (Some(d), Some(s)) = (buf.get_mut(n..n + len), tmp.get(..len)) {
            d.copy_from_slice(s);
        }
        n += len;
    }
    let ts = (now_ms & 0xFF_FFFF) as u32;
    match LogData::new(b.id, ts, buf.get(..n).unwrap_or(&[])) {
        Some(d) => d.encode(),
        None => Packet::NULL,
    }
}

/// `v` as the wire bytes of `ty`; returns the size.
fn encode_value(v: f64, ty: LogType, out: &mut [u8; 4]) -> usize {
    fn int(v: f64, lo: f64, hi: f64) -> i64 {
        if v.is_nan() {
            0
        } else {
            v.trunc().clamp(lo, hi) as i64
        }
    }
    let bytes: [u8; 4] = match ty {
        LogType::U8 => [int(v, 0.0, 255.0) as u8, 0, 0, 0],
        LogType::I8 => [(int(v, -128.0, 127.0) as i8) as u8, 0, 0, 0],
        LogType::U16 => {
            let b = (int(v, 0.0, 65535.0) as u16).to_le_bytes();
            [b[0], b[1], 0, 0]
        }
        LogType::I16 => {
            let b = (int(v, -32768.0, 32767.0) as i16).to_le_bytes();
            [b[0], b[1], 0, 0]
        }
        LogType::U32 => (int(v, 0.0, 4_294_967_295.0) as u32).to_le_bytes(),
        LogType::I32 => (int(v, -2_147_483_648.0, 2_147_483_647.0) as i32).to_le_bytes(),
        LogType::F32 => (v as f32).to_le_bytes(),
        LogType::F16 => {
            let b = f32_to_f16(v as f32).to_le_bytes();
            [b[0], b[1], 0, 0]
        }
    };
    *out = bytes;
    ty.size()
}

#[cfg(test)]
mod tests {
    use super::*;
    use streamline_crtp::log::{LogOp, LogOps};

    fn server() -> LogServer {
        LogServer::new(crazyflie_log_vars())
    }

    fn ctl(s: &mut LogServer, c: LogControl, now: u64) -> LogControlReply {
        LogControlReply::decode(&s.handle(&c.encode(), now).unwrap()).unwrap()
    }

    fn ops(v: &[(u16, LogType)]) -> LogOps {
        LogOps::new(v.iter().map(|&(id, t)| LogOp::toc(id, t)).collect()).unwrap()
    }

    #[test]
    fn toc_has_required_variables_and_limits() {
        let s = server();
        let names: Vec<String> = s.items().iter().map(|i| i.full_name()).collect();
        for n in [
            "stateEstimate.x",
            "stateEstimate.vz",
            "stabilizer.yaw",
            "pm.vbat",
            "pm.state",
            "supervisor.info",
            "radio.rssi",
        ] {
            assert!(names.iter().any(|x| x == n), "{n}");
        }
        assert_eq!(names.len(), var::COUNT);
        let mut s = s;
        let r = s
            .handle(&LogTocRequest(TocRequest::GetInfo).encode(), 0)
            .unwrap();
        assert_eq!(r.data()[7..], [16, 128]);
        // stateEstimate.x is a float: type 7, no flag bits.
        assert_eq!(s.items()[0].type_byte(), 0x07);
        assert_eq!(s.items()[var::SUPERVISOR_INFO as usize].type_byte(), 0x02);
    }

    #[test]
    fn block_lifecycle_and_errors() {
        let mut s = server();
        let c = LogControl::CreateBlock {
            block: 1,
            ops: ops(&[(var::EST_X, LogType::F32), (var::PM_VBAT, LogType::F16)]),
        };
        assert_eq!(ctl(&mut s, c.clone(), 0).errno, 0);
        assert_eq!(ctl(&mut s, c, 0).errno, EEXIST);
        let missing_var = LogControl::AppendBlock {
            block: 1,
            ops: ops(&[(999, LogType::F32)]),
        };
        assert_eq!(ctl(&mut s, missing_var, 0).errno, ENOENT);
        // 26 bytes at most: six floats fit a fresh block, a seventh does not; the
        // ones before the failing op stay, as the firmware appends op by op.
        let c3 = LogControl::CreateBlock {
            block: 3,
            ops: ops(&[(0, LogType::F32); 7]),
        };
        assert_eq!(ctl(&mut s, c3, 0).errno, E2BIG);
        assert_eq!(s.blocks[s.index(3).unwrap()].data_len(), 24);
        let start_missing = LogControl::StartBlock {
            block: 9,
            period_10ms: 1,
        };
        assert_eq!(ctl(&mut s, start_missing, 0).errno, ENOENT);

        let start = LogControl::StartBlock {
            block: 1,
            period_10ms: 10,
        };
        assert_eq!(ctl(&mut s, start, 1000).errno, 0);
        let mut out = Vec::new();
        let value = |id: u16| if id == var::EST_X { 1.5 } else { 3.7 };
        for t in 1000..=1300 {
            s.poll(t, &value, &mut |p| out.push(p));
        }
        assert_eq!(out.len(), 3, "100 ms period over 300 ms");
        let d = LogData::decode(&out[0]).unwrap();
        assert_eq!((d.block(), d.timestamp_ms()), (1, 1100));
        assert_eq!(&d.values()[..4], &1.5f32.to_le_bytes());
        assert_eq!(&d.values()[4..], &f32_to_f16(3.7).to_le_bytes());

        assert_eq!(ctl(&mut s, LogControl::StopBlock { block: 1 }, 0).errno, 0);
        out.clear();
        s.poll(5000, &value, &mut |p| out.push(p));
        assert!(out.is_empty());
        assert_eq!(
            ctl(&mut s, LogControl::DeleteBlock { block: 1 }, 0).errno,
            0
        );
        assert_eq!(
            ctl(&mut s, LogControl::DeleteBlock { block: 1 }, 0).errno,
            ENOENT
        );
        let r = ctl(&mut s, LogControl::Reset, 0);
        assert_eq!((r.command, r.errno), (CMD_RESET, 0));
    }

    #[test]
    fn limits_on_blocks_and_ops() {
        let mut s = server();
        for b in 0..16 {
            let c = LogControl::CreateBlock {
                block: b,
                ops: ops(&[(0, LogType::U8); 8]),
            };
            assert_eq!(ctl(&mut s, c, 0).errno, 0, "block {b}");
        }
        let c = LogControl::CreateBlock {
            block: 16,
            ops: ops(&[]),
        };
        assert_eq!(ctl(&mut s, c, 0).errno, ENOMEM);
        // 16 × 8 = 128 ops in use: one more is refused.
        let a = LogControl::AppendBlock {
            block: 0,
            ops: ops(&[(0, LogType::U8)]),
        };
        assert_eq!(ctl(&mut s, a, 0).errno, ENOMEM);
    }

    #[test]
    fn timestamp_wraps_at_24_bits_and_single_shot() {
        let mut s = server();
        let c = LogControl::CreateBlock {
            block: 2,
            ops: ops(&[(var::PM_STATE, LogType::I8)]),
        };
        ctl(&mut s, c, 0);
        let shot = LogControl::StartBlockV2 {
            block: 2,
            period_ms: 0,
        };
        ctl(&mut s, shot, 0);
        let mut out = Vec::new();
        let t = (1u64 << 24) + 5;
        s.poll(t, &|_| -3.9, &mut |p| out.push(p));
        s.poll(t + 100, &|_| -3.9, &mut |p| out.push(p));
        assert_eq!(out.len(), 1);
        let d = LogData::decode(&out[0]).unwrap();
        assert_eq!(d.timestamp_ms(), 5);
        assert_eq!(d.values(), &[(-3i8) as u8], "truncation toward zero");
    }
}
