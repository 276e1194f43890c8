//! The parameter subsystem as the firmware serves it (port 2): TOC v2 with CRC, read, write,
//! set by name, extended type and default value.
//!
//! Behaviour follows crazyflie-firmware: src/modules/src/param_logic.c (`paramTOCProcess`,
//! `paramReadProcess`, `paramWriteProcess`, `paramSetByName`, the V2 misc commands):
//!
//! * GET_INFO_V2 answers count and CRC; GET_ITEM_V2 past the end answers `02` alone.
//! * A read of an unknown id answers `id, ENOENT`.
//! * A write is echoed; an unknown id answers `id, ENOENT`; a read-only parameter gets no
//!   answer and keeps its value.
//! * SET_BY_NAME answers ENOENT (no such name), EACCES (read-only) or EINVAL (the type byte
//!   is not the parameter's type with the core, read-only and extended bits cleared).
//!
//! Deviations, stated: the firmware's CRC is taken over its in-memory table (addresses
//! included), so its value differs between builds; here it is a CRC32 over the TOC as it
//! travels (id, type, names), which keeps the only property a client relies on: the same TOC
//! gives the same CRC, a different one a different CRC. A write whose value length does not
//! match the type is ignored without an answer (the firmware copies the type's size from the
//! packet buffer whatever was received).

use streamline_crtp::param::{
    EACCES, EINVAL, ENOENT, ParamMisc, ParamReadReply, ParamReadRequest, ParamTocReply,
    ParamTocRequest, ParamType, ParamValue, ParamWrite, RawValue, SetByNameReply,
};
use streamline_crtp::toc::{TocInfo, TocItem, TocReply, TocRequest};
use streamline_crtp::{Command, Packet};

/// Type byte flag: core parameter (stable API).
pub const CORE: u8 = 0x20;
/// Type byte flag: read-only.
pub const RONLY: u8 = 0x40;
/// Type byte flag: has an extended type (here always "persistent").
pub const EXTENDED: u8 = 0x10;
/// Extended type value: persistent parameter.
pub const EXT_PERSISTENT: u8 = 1;

/// One parameter of the simulated firmware.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamDef {
    /// Group, e.g. `stabilizer`.
    pub group: &'static str,
    /// Name within the group, e.g. `estimator`.
    pub name: &'static str,
    /// Type byte as in the TOC (kind code plus [`CORE`], [`RONLY`], [`EXTENDED`]).
    pub type_byte: u8,
    /// Value at boot.
    pub default: ParamValue,
}

/// Ids of the parameters the simulator itself reads, in TOC order.
pub mod id {
    /// `stabilizer.estimator` u8 (core): 0 auto, 1 complementary, 2 Kalman.
    pub const STABILIZER_ESTIMATOR: u16 = 0;
    /// `stabilizer.controller` u8 (core): 0 auto, 1 PID, 2 Mellinger, 3 INDI, 4 Brescianini.
    pub const STABILIZER_CONTROLLER: u16 = 1;
    /// `stabilizer.stop` u8 (core): non-zero is an emergency stop.
    pub const STABILIZER_STOP: u16 = 2;
    /// `kalman.resetEstimation` u8 (core): writing non-zero resets the estimate.
    pub const KALMAN_RESET: u16 = 3;
    /// `kalman.initialX` float, m.
    pub const KALMAN_INITIAL_X: u16 = 4;
    /// `kalman.initialY` float, m.
    pub const KALMAN_INITIAL_Y: u16 = 5;
    /// `kalman.initialZ` float, m.
    pub const KALMAN_INITIAL_Z: u16 = 6;
    /// `kalman.initialYaw` float, rad.
    pub const KALMAN_INITIAL_YAW: u16 = 7;
    /// `commander.enHighLevel` u8 (core), deprecated: has no effect (the high-level
    /// commander is always on, crazyflie-firmware: src/modules/src/commander.c).
    pub const COMMANDER_EN_HIGH_LEVEL: u16 = 8;
    /// `locSrv.extPosStdDev` float (core), m.
    pub const LOC_EXT_POS_STD: u16 = 9;
    /// `locSrv.extQuatStdDev` float (core).
    pub const LOC_EXT_QUAT_STD: u16 = 10;
    /// `hlCommander.vtoff` float (core), m/s.
    pub const HL_VTOFF: u16 = 11;
    /// `hlCommander.vland` float (core), m/s.
    pub const HL_VLAND: u16 = 12;
    /// `hlCommander.groupmask` u8 (core).
    pub const HL_GROUPMASK: u16 = 13;
    /// `posCtlPid.xyVelMax` float, m/s.
    pub const XY_VEL_MAX: u16 = 14;
    /// `posCtlPid.zVelMax` float, m/s.
    pub const Z_VEL_MAX: u16 = 15;
    /// `posCtlPid.rLimit` float, deg.
    pub const R_LIMIT: u16 = 16;
    /// `posCtlPid.pLimit` float, deg.
    pub const P_LIMIT: u16 = 17;
    /// `pm.lowVoltage` float (core, persistent), V.
    pub const PM_LOW_VOLTAGE: u16 = 18;
    /// `pm.criticalLowVoltage` float (core, persistent), V.
    pub const PM_CRITICAL_LOW_VOLTAGE: u16 = 19;
    /// `cpu.id0` u32 (core, read-only).
    pub const CPU_ID0: u16 = 20;
    /// First of the nine `pid_attitude.{roll,pitch,yaw}_{kp,ki,kd}` floats (Crazyswarm2's
    /// default configuration writes them on connect; the simulated controller ignores them).
    pub const PID_ATTITUDE_FIRST: u16 = 21;
}

/// The simulated firmware's parameters (names and types from crazyflie-firmware:
/// src/modules/src/stabilizer.c, estimator_kalman.c, commander.c,
/// crtp_localization_service.c, crtp_commander_high_level.c, position_controller_pid.c,
/// src/hal/src/pm_stm32f4.c, src/modules/src/system.c, controller/attitude_pid_controller.c).
pub fn crazyflie_params(cpu_id: u32) -> Vec<ParamDef> {
    use ParamValue::{F32, U8, U32};
    let d = |group, name, type_byte, default| ParamDef {
        group,
        name,
        type_byte,
        default,
    };
    let u8c = 0x08 | CORE;
    let fc = 0x06 | CORE;
    vec![
        d("stabilizer", "estimator", u8c, U8(2)),
        d("stabilizer", "controller", u8c, U8(1)),
        d("stabilizer", "stop", u8c, U8(0)),
        d("kalman", "resetEstimation", u8c, U8(0)),
        d("kalman", "initialX", 0x06, F32(0.0)),
        d("kalman", "initialY", 0x06, F32(0.0)),
        d("kalman", "initialZ", 0x06, F32(0.0)),
        d("kalman", "initialYaw", 0x06, F32(0.0)),
        d("commander", "enHighLevel", u8c, U8(0)),
        d("locSrv", "extPosStdDev", fc, F32(0.01)),
        d("locSrv", "extQuatStdDev", fc, F32(4.5e-3)),
        d("hlCommander", "vtoff", fc, F32(0.5)),
        d("hlCommander", "vland", fc, F32(0.5)),
        d("hlCommander", "groupmask", u8c, U8(0)),
        d("posCtlPid", "xyVelMax", 0x06, F32(1.0)),
        d("posCtlPid", "zVelMax", 0x06, F32(1.0)),
        d("posCtlPid", "rLimit", 0x06, F32(20.0)),
        d("posCtlPid", "pLimit", 0x06, F32(20.0)),
        d("pm", "lowVoltage", fc | EXTENDED, F32(3.2)),
        d("pm", "criticalLowVoltage", fc | EXTENDED, F32(3.0)),
        d("cpu", "id0", 0x0A | CORE | RONLY, U32(cpu_id)),
        d("pid_attitude", "roll_kp", 0x06, F32(6.0)),
        d("pid_attitude", "roll_ki", 0x06, F32(3.0)),
        d("pid_attitude", "roll_kd", 0x06, F32(0.0)),
        d("pid_attitude", "pitch_kp", 0x06, F32(6.0)),
        d("pid_attitude", "pitch_ki", 0x06, F32(3.0)),
        d("pid_attitude", "pitch_kd", 0x06, F32(0.0)),
        d("pid_attitude", "yaw_kp", 0x06, F32(6.0)),
        d("pid_attitude", "yaw_ki", 0x06, F32(1.0)),
        d("pid_attitude", "yaw_kd", 0x06, F32(0.35)),
    ]
}

/// CRC32 (IEEE 802.3, reflected, as zlib computes it).
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            let mask = (crc & 1).wrapping_neg();
            crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
        }
    }
    !crc
}

/// CRC of a TOC as it travels: every item's id, type and names.
pub(crate) fn toc_crc(items: &[TocItem]) -> u32 {
    let mut bytes = Vec::new();
    for it in items {
        bytes.extend_from_slice(&it.id().to_le_bytes());
        bytes.push(it.type_byte());
        bytes.extend_from_slice(it.group().as_bytes());
        bytes.push(0);
        bytes.extend_from_slice(it.name().as_bytes());
        bytes.push(0);
    }
    crc32(&bytes)
}

/// What a port-2 packet did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ParamOutcome {
    /// The answer to send, if the firmware sends one.
    pub reply: Option<Packet>,
    /// The id of a parameter whose value was changed by the packet.
    pub changed: Option<u16>,
}

/// The parameter table of one simulated Crazyflie; values persist until it reboots.
#[derive(Debug, Clone)]
pub struct ParamTable {
    defs: Vec<ParamDef>,
    items: Vec<TocItem>,
    values: Vec<ParamValue>,
    crc: u32,
}

impl ParamTable {
    /// A table over `defs` (ids are positions); definitions whose names do not fit a TOC item
    /// are left out.
    pub fn new(defs: Vec<ParamDef>) -> ParamTable {
        let mut kept = Vec::new();
        let mut items = Vec::new();
        for d in defs {
            let id = items.len() as u16;
            if let Ok(it) = TocItem::new(id, d.type_byte, d.group, d.name) {
                items.push(it);
                kept.push(d);
            }
        }
        let values = kept.iter().map(|d| d.default).collect();
        let crc = toc_crc(&items);
        ParamTable {
            defs: kept,
            items,
            values,
            crc,
        }
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.defs.len()
    }

    /// True if there are none.
    pub fn is_empty(&self) -> bool {
        self.defs.is_empty()
    }

    /// The TOC CRC.
    pub fn crc(&self) -> u32 {
        self.crc
    }

    /// The TOC items in id order.
    pub fn items(&self) -> &[TocItem] {
        &self.items
    }

    /// Id of `group.name`.
    pub fn id_of(&self, full_name: &str) -> Option<u16> {
        self.defs
            .iter()
            .position(|d| {
                full_name.len() == d.group.len() + 1 + d.name.len()
                    && full_name.starts_with(d.group)
                    && full_name.ends_with(d.name)
                    && full_name.as_bytes().get(d.group.len()) == Some(&b'.')
            })
            .map(|i| i as u16)
    }

    /// Current value of `id`.
    pub fn get(&self, id: u16) -> Option<ParamValue> {
        self.values.get(usize::from(id)).copied()
    }

    /// Current value of `id` as a double (0 for an unknown id).
    pub fn f64(&self, id: u16) -> f64 {
        self.get(id).map_or(0.0, |v| v.as_f64())
    }

    /// Current value of `group.name`.
    pub fn get_by_name(&self, full_name: &str) -> Option<ParamValue> {
        self.id_of(full_name).and_then(|id| self.get(id))
    }

    /// Set `id` from on-board code (read-only parameters included); false if the id is
    /// unknown or the value has another kind.
    pub fn set(&mut self, id: u16, value: ParamValue) -> bool {
        let i = usize::from(id);
        let Some(d) = self.defs.get(i) else {
            return false;
        };
        if ParamType(d.type_byte).kind() != Some(value.kind()) {
            return false;
        }
        if let Some(v) = self.values.get_mut(i) {
            *v = value;
        }
        true
    }

    /// Answer one port-2 packet from the host.
    pub fn handle(&mut self, packet: &Packet) -> ParamOutcome {
        match packet.channel() {
            0 => self.toc(packet),
            1 => self.read(packet),
            2 => self.write(packet),
            _ => self.misc(packet),
        }
    }

    fn toc(&self, packet: &Packet) -> ParamOutcome {
        let Ok(ParamTocRequest(req)) = ParamTocRequest::decode(packet) else {
            return ParamOutcome::default();
        };
        let reply = match req {
            TocRequest::GetInfo => TocReply::Info {
                info: TocInfo {
                    count: self.items.len() as u16,
                    crc32: self.crc,
                },
                limits: None,
            },
            TocRequest::GetItem { id } => match self.items.get(usize::from(id)) {
                Some(it) => TocReply::Item(it.clone()),
                None => TocReply::NoSuchItem,
            },
        };
        ParamOutcome {
            reply: Some(ParamTocReply(reply).encode()),
            changed: None,
        }
    }

    fn read(&self, packet: &Packet) -> ParamOutcome {
        let Ok(ParamReadRequest { id }) = ParamReadRequest::decode(packet) else {
            return ParamOutcome::default();
        };
        let reply = match self.get(id) {
            Some(v) => ParamReadReply {
                id,
                status: 0,
                value: v.to_raw(),
            },
            None => ParamReadReply {
                id,
                status: ENOENT,
                value: RawValue::default(),
            },
        };
        ParamOutcome {
            reply: Some(reply.encode()),
            changed: None,
        }
    }

    fn write(&mut self, packet: &Packet) -> ParamOutcome {
        let Ok(w) = ParamWrite::decode(packet) else {
            return ParamOutcome::default();
        };
        let i = usize::from(w.id);
        let Some(d) = self.defs.get(i) else {
            let nak = RawValue::new(&[ENOENT]).unwrap_or_default();
            return ParamOutcome {
                reply: Some(
                    ParamWrite {
                        id: w.id,
                        value: nak,
                    }
                    .encode(),
                ),
                changed: None,
            };
        };
        if d.type_byte & RONLY != 0 {
            return ParamOutcome::default();
        }
        let Some(kind) = ParamType(d.type_byte).kind() else {
            return ParamOutcome::default();
        };
        let Ok(v) = ParamValue::decode(kind, w.value.as_slice()) else {
            return ParamOutcome::default();
        };
        self.set(w.id, v);
        ParamOutcome {
            reply: Some(packet_echo(packet)),
            changed: Some(w.id),
        }
    }

    fn misc(&mut self, packet: &Packet) -> ParamOutcome {
        let Ok(msg) = ParamMisc::decode(packet) else {
            return ParamOutcome::default();
        };
        match msg {
            ParamMisc::SetByName(s) => {
                let full = format!("{}.{}", s.group(), s.name());
                let (errno, changed) = match self.id_of(&full) {
                    None => (ENOENT, None),
                    Some(id) => {
                        let d = &self.defs[usize::from(id)];
                        if d.type_byte & RONLY != 0 {
                            (EACCES, None)
                        } else if s.type_byte() != d.type_byte & !(CORE | RONLY | EXTENDED) {
                            (EINVAL, None)
                        } else {
                            match ParamType(d.type_byte)
                                .kind()
                                .and_then(|k| ParamValue::decode(k, s.value().as_slice()).ok())
                            {
                                Some(v) => {
                                    self.set(id, v);
                                    (0, Some(id))
                                }
                                None => (EINVAL, None),
                            }
                        }
                    }
                };
                let reply = SetByNameReply::new(s.group(), s.name(), errno)
                    .ok()
                    .map(|r| ParamMisc::SetByNameReply(r).encode());
                ParamOutcome { reply, changed }
            }
            ParamMisc::GetExtendedType { id } => {
                let result = match self.defs.get(usize::from(id)) {
                    Some(d) if d.type_byte & EXTENDED != 0 => Ok(EXT_PERSISTENT),
                    _ => Err(ENOENT),
                };
                ParamOutcome {
                    reply: Some(ParamMisc::ExtendedTypeReply { id, result }.encode()),
                    changed: None,
                }
            }
            ParamMisc::GetDefaultValue { id } => {
                let result = match self.defs.get(usize::from(id)) {
                    Some(d) if d.type_byte & RONLY == 0 => Ok(d.default.to_raw()),
                    _ => Err(ENOENT),
                };
                ParamOutcome {
                    reply: Some(ParamMisc::DefaultValueReply { id, result }.encode()),
                    changed: None,
                }
            }
            // Replies and CF-to-host messages arriving from a host are ignored.
            _ => ParamOutcome::default(),
        }
    }
}

fn packet_echo(p: &Packet) -> Packet {
    // Echo with cflib-style link bits: the firmware reuses the received packet.
    Packet::new(p.port(), p.channel(), p.data()).unwrap_or(*p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use streamline_crtp::param::SetByName;

    fn table() -> ParamTable {
        ParamTable::new(crazyflie_params(0x1234_5678))
    }

    #[test]
    fn crc32_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn ids_match_names() {
        let t = table();
        assert_eq!(
            t.id_of("stabilizer.estimator"),
            Some(id::STABILIZER_ESTIMATOR)
        );
        assert_eq!(t.id_of("kalman.resetEstimation"), Some(id::KALMAN_RESET));
        assert_eq!(
            t.id_of("commander.enHighLevel"),
            Some(id::COMMANDER_EN_HIGH_LEVEL)
        );
        assert_eq!(t.id_of("locSrv.extPosStdDev"), Some(id::LOC_EXT_POS_STD));
        assert_eq!(t.id_of("hlCommander.groupmask"), Some(id::HL_GROUPMASK));
        assert_eq!(
            t.id_of("pm.criticalLowVoltage"),
            Some(id::PM_CRITICAL_LOW_VOLTAGE)
        );
        assert_eq!(t.id_of("cpu.id0"), Some(id::CPU_ID0));
        assert_eq!(t.id_of("stabilizerXestimator"), None);
        assert_eq!(
            t.id_of("pid_attitude.yaw_kd"),
            Some(id::PID_ATTITUDE_FIRST + 8)
        );
        assert_eq!(t.len(), 30);
    }

    #[test]
    fn toc_info_and_items() {
        let mut t = table();
        let r = t.handle(&ParamTocRequest(TocRequest::GetInfo).encode());
        let reply = ParamTocReply::decode(&r.reply.unwrap()).unwrap();
        assert_eq!(
            reply.0,
            TocReply::Info {
                info: TocInfo {
                    count: 30,
                    crc32: t.crc()
                },
                limits: None
            }
        );
        let r = t.handle(&ParamTocRequest(TocRequest::GetItem { id: 0 }).encode());
        let ParamTocReply(TocReply::Item(it)) = ParamTocReply::decode(&r.reply.unwrap()).unwrap()
        else {
            panic!()
        };
        assert_eq!(
            (it.full_name().as_str(), it.type_byte()),
            ("stabilizer.estimator", 0x28)
        );
        let r = t.handle(&ParamTocRequest(TocRequest::GetItem { id: 999 }).encode());
        assert_eq!(r.reply.unwrap().data(), &[0x02]);
    }

    #[test]
    fn read_write_and_errors() {
        let mut t = table();
        let r = t.handle(
            &ParamReadRequest {
                id: id::LOC_EXT_POS_STD,
            }
            .encode(),
        );
        let rr = ParamReadReply::decode(&r.reply.unwrap()).unwrap();
        assert_eq!(rr.value.as_slice(), &0.01f32.to_le_bytes());
        let r = t.handle(&ParamReadRequest { id: 500 }.encode());
        assert_eq!(r.reply.unwrap().data(), &[0xF4, 0x01, ENOENT]);

        let w = ParamWrite {
            id: id::HL_GROUPMASK,
            value: RawValue::new(&[3]).unwrap(),
        }
        .encode();
        let r = t.handle(&w);
        assert_eq!(r.reply.unwrap().data(), w.data(), "write is echoed");
        assert_eq!(r.changed, Some(id::HL_GROUPMASK));
        assert_eq!(t.get(id::HL_GROUPMASK), Some(ParamValue::U8(3)));

        // Read-only: no answer, no change.
        let w = ParamWrite {
            id: id::CPU_ID0,
            value: RawValue::new(&[0; 4]).unwrap(),
        };
        assert_eq!(t.handle(&w.encode()), ParamOutcome::default());
        assert_eq!(t.get(id::CPU_ID0), Some(ParamValue::U32(0x1234_5678)));
        // Unknown id: id, ENOENT.
        let w = ParamWrite {
            id: 77,
            value: RawValue::new(&[1]).unwrap(),
        };
        assert_eq!(
            t.handle(&w.encode()).reply.unwrap().data(),
            &[77, 0, ENOENT]
        );
    }

    #[test]
    fn set_by_name_checks_type_and_access() {
        let mut t = table();
        let ok = SetByName::new("stabilizer", "estimator", ParamValue::U8(1)).unwrap();
        let r = t.handle(&ParamMisc::SetByName(ok).encode());
        let ParamMisc::SetByNameReply(rep) = ParamMisc::decode(&r.reply.unwrap()).unwrap() else {
            panic!()
        };
        assert_eq!(rep.errno(), 0);
        assert_eq!(t.get(id::STABILIZER_ESTIMATOR), Some(ParamValue::U8(1)));
        let errno = |t: &mut ParamTable, s: SetByName| {
            let r = t.handle(&ParamMisc::SetByName(s).encode());
            match ParamMisc::decode(&r.reply.unwrap()).unwrap() {
                ParamMisc::SetByNameReply(rep) => rep.errno(),
                _ => panic!(),
            }
        };
        let bad_type = SetByName::new("stabilizer", "estimator", ParamValue::F32(1.0)).unwrap();
        assert_eq!(errno(&mut t, bad_type), EINVAL);
        let missing = SetByName::new("no", "such", ParamValue::U8(1)).unwrap();
        assert_eq!(errno(&mut t, missing), ENOENT);
        let ro = SetByName::new("cpu", "id0", ParamValue::U32(1)).unwrap();
        assert_eq!(errno(&mut t, ro), EACCES);
    }

    #[test]
    fn extended_type_and_default() {
        let mut t = table();
        let r = t.handle(
            &ParamMisc::GetExtendedType {
                id: id::PM_LOW_VOLTAGE,
            }
            .encode(),
        );
        assert_eq!(
            ParamMisc::decode(&r.reply.unwrap()).unwrap(),
            ParamMisc::ExtendedTypeReply {
                id: id::PM_LOW_VOLTAGE,
                result: Ok(EXT_PERSISTENT)
            }
        );
        let r = t.handle(&ParamMisc::GetExtendedType { id: 0 }.encode());
        assert!(matches!(
            ParamMisc::decode(&r.reply.unwrap()).unwrap(),
            ParamMisc::ExtendedTypeReply {
                result: Err(ENOENT),
                ..
            }
        ));
        let r = t.handle(&ParamMisc::GetDefaultValue { id: id::HL_VTOFF }.encode());
        assert_eq!(
            ParamMisc::decode(&r.reply.unwrap()).unwrap(),
            ParamMisc::DefaultValueReply {
                id: id::HL_VTOFF,
                result: Ok(ParamValue::F32(0.5).to_raw())
            }
        );
    }
}
