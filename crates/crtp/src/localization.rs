//! Port 6: localization — external position and pose (motion capture), packed swarm
//! positions and poses, and the pre-supervisor emergency stop.
//!
//! Source: crazyflie-firmware: src/modules/src/crtp_localization_service.c,
//! src/modules/interface/crtp_localization_service.h (packet structs, `my_id`, item counting);
//! crazyflie_cpp: include/crazyflie_cpp/crtp.h and src/Crazyflie.cpp (packed senders);
//! cflib: crazyflie/localization.py.
//!
//! Positions are metres in the world frame (ENU, z up); quaternions are `[x, y, z, w]`, body to
//! world. Packed items travel as `i16` millimetres and a compressed quaternion, quantised as in
//! [`crate::setpoint::quantize_milli`] (±32.767 m, clamped) and [`crate::quat::compress`].

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::packet::{Packet, port};
use crate::quat;
use crate::setpoint::{quantize_milli, writer_packet};
use crate::wire::{Reader, Writer};
use thiserror::Error;

/// Channel 1 type byte: emergency stop.
pub const TYPE_EMERGENCY_STOP: u8 = 3;
/// Channel 1 type byte: emergency-stop watchdog keepalive.
pub const TYPE_EMERGENCY_STOP_WATCHDOG: u8 = 4;
/// Channel 1 type byte: external pose.
pub const TYPE_EXT_POSE: u8 = 8;
/// Channel 1 type byte: packed external poses.
pub const TYPE_EXT_POSE_PACKED: u8 = 9;

/// Items per packed-position packet (4 × 7 = 28 bytes).
pub const POSITIONS_PER_PACKET: usize = 4;
/// Items per packed-pose packet (1 + 2 × 11 = 23 bytes).
pub const POSES_PER_PACKET: usize = 2;

const POSITION_ITEM_LEN: usize = 7;
const POSE_ITEM_LEN: usize = 11;

/// Why a packed localization packet could not be built.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum LocalizationError {
    /// More items than fit one packet.
    #[error("a packed packet holds at most {max} items, got {got}")]
    TooManyItems {
        /// items that fit
        max: usize,
        /// items given
        got: usize,
    },
}

/// The id a Crazyflie answers to in packed packets: the low byte of its radio address
/// (e.g. `0xE7E7E7E701` → `0x01`; firmware `my_id`).
pub fn id_from_address(address: u64) -> u8 {
    (address & 0xFF) as u8
}

fn milli(v: i16) -> f32 {
    f32::from(v) / 1000.0
}

fn si_fields(out: &mut Vec<Field>, p: [f32; 3]) {
    for (name, v) in ["x", "y", "z"].into_iter().zip(p) {
        out.push(Field::with_unit(name, f64::from(v), "m"));
    }
}

fn quat_fields(out: &mut Vec<Field>, q: [f32; 4]) {
    for (name, v) in ["qx", "qy", "qz", "qw"].into_iter().zip(q) {
        out.push(Field::new(name, Value::Float(f64::from(v))));
    }
}

/// Channel 0: external position measurement, 12 bytes (cflib `send_extpos`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExternalPosition {
    /// position x, y, z, m, world frame
    pub position: [f32; 3],
}

impl Command for ExternalPosition {
    const PORT: u8 = port::LOCALIZATION;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        for v in self.position {
            w.f32(v);
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "external position")?;
        let mut r = Reader::new(packet.data(), "external position");
        let position = [r.f32()?, r.f32()?, r.f32()?];
        r.finish()?;
        Ok(ExternalPosition { position })
    }
}

impl Describe for ExternalPosition {
    fn kind(&self) -> &'static str {
        "external_position"
    }

    fn fields(&self) -> Vec<Field> {
        let mut v = Vec::new();
        si_fields(&mut v, self.position);
        v
    }
}

/// External pose measurement (channel 1 type 8; cflib `send_extpose`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExternalPose {
    /// position x, y, z, m, world frame
    pub position: [f32; 3],
    /// attitude `[x, y, z, w]`, body to world (sent as four `f32`, not compressed)
    pub orientation: [f32; 4],
}

/// One packed position item: `{id u8, x, y, z i16 mm}`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PackedPosition {
    /// Crazyflie id (low byte of its radio address, see [`id_from_address`])
    pub id: u8,
    /// position x, y, z, m, world frame (sent as whole mm)
    pub position: [f32; 3],
}

/// One packed pose item: `{id u8, x, y, z i16 mm, quat u32 compressed}`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PackedPose {
    /// Crazyflie id (low byte of its radio address, see [`id_from_address`])
    pub id: u8,
    /// position x, y, z, m, world frame (sent as whole mm)
    pub position: [f32; 3],
    /// attitude `[x, y, z, w]`, body to world (sent compressed)
    pub orientation: [f32; 4],
}

const ZERO_POSITION: PackedPosition = PackedPosition {
    id: 0,
    position: [0.0; 3],
};
const ZERO_POSE: PackedPose = PackedPose {
    id: 0,
    position: [0.0; 3],
    orientation: [0.0; 4],
};

/// Channel 2: up to [`POSITIONS_PER_PACKET`] positions for a swarm (Crazyswarm's broadcast).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PackedPositions {
    items: [PackedPosition; POSITIONS_PER_PACKET],
    len: u8,
}

impl PackedPositions {
    /// A packet with `items` (at most [`POSITIONS_PER_PACKET`]).
    pub fn new(items: &[PackedPosition]) -> Result<PackedPositions, LocalizationError> {
        if items.len() > POSITIONS_PER_PACKET {
            return Err(LocalizationError::TooManyItems {
                max: POSITIONS_PER_PACKET,
                got: items.len(),
            });
        }
        let mut a = [ZERO_POSITION; POSITIONS_PER_PACKET];
        a[..items.len()].copy_from_slice(items);
        Ok(PackedPositions {
            items: a,
            len: items.len() as u8,
        })
    }

    /// The items, in wire order.
    pub fn items(&self) -> &[PackedPosition] {
        &self.items[..self.len as usize]
    }
}

impl Command for PackedPositions {
    const PORT: u8 = port::LOCALIZATION;
    const CHANNEL: u8 = 2;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        for it in self.items() {
            w.u8(it.id);
            for v in it.position {
                w.i16(quantize_milli(v));
            }
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "packed external positions")?;
        let d = packet.data();
        let n = d.len() / POSITION_ITEM_LEN;
        if d.len() % POSITION_ITEM_LEN != 0 || n > POSITIONS_PER_PACKET {
            return Err(DecodeError::Length {
                what: "packed external positions",
                expected: (n * POSITION_ITEM_LEN).min(POSITIONS_PER_PACKET * POSITION_ITEM_LEN),
                got: d.len(),
            });
        }
        let mut r = Reader::new(d, "packed external positions");
        let mut items = [ZERO_POSITION; POSITIONS_PER_PACKET];
        for it in items.iter_mut().take(n) {
            *it = read_position_item(&mut r)?;
        }
        r.finish()?;
        Ok(PackedPositions {
            items,
            len: n as u8,
        })
    }
}

fn read_position_item(r: &mut Reader<'_>) -> Result<PackedPosition, DecodeError> {
    Ok(PackedPosition {
        id: r.u8()?,
        position: [milli(r.i16()?), milli(r.i16()?), milli(r.i16()?)],
    })
}

fn read_pose_item(r: &mut Reader<'_>) -> Result<PackedPose, DecodeError> {
    Ok(PackedPose {
        id: r.u8()?,
        position: [milli(r.i16()?), milli(r.i16()?), milli(r.i16()?)],
        orientation: quat::decompress(r.u32()?),
    })
}

impl Describe for PackedPositions {
    fn kind(&self) -> &'static str {
        "packed_external_positions"
    }

    fn fields(&self) -> Vec<Field> {
        let mut v = Vec::new();
        for it in self.items() {
            v.push(Field::new("id", Value::Int(i64::from(it.id))));
            si_fields(&mut v, it.position);
        }
        v
    }
}

/// Channel 1 type 9 payload: up to [`POSES_PER_PACKET`] poses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PackedPoses {
    items: [PackedPose; POSES_PER_PACKET],
    len: u8,
}

impl PackedPoses {
    /// A packet with `items` (at most [`POSES_PER_PACKET`]).
    pub fn new(items: &[PackedPose]) -> Result<PackedPoses, LocalizationError> {
        if items.len() > POSES_PER_PACKET {
            return Err(LocalizationError::TooManyItems {
                max: POSES_PER_PACKET,
                got: items.len(),
            });
        }
        let mut a = [ZERO_POSE; POSES_PER_PACKET];
        a[..items.len()].copy_from_slice(items);
        Ok(PackedPoses {
            items: a,
            len: items.len() as u8,
        })
    }

    /// The items, in wire order.
    pub fn items(&self) -> &[PackedPose] {
        &self.items[..self.len as usize]
    }
}

/// Channel 1 ("generic localization"): the types a ground station sends.
///
/// Types 2 (LPP short packet) and 11 (Lighthouse persist) and the Crazyflie-to-host streams
/// are not modelled and decode as [`DecodeError::UnknownType`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LocalizationGeneric {
    /// Type 3: emergency stop (protocol < 12; the supervisor port replaces it).
    EmergencyStop,
    /// Type 4: emergency-stop watchdog keepalive (protocol < 12).
    EmergencyStopWatchdog,
    /// Type 8: external pose.
    ExternalPose(ExternalPose),
    /// Type 9: packed external poses.
    PackedPoses(PackedPoses),
}

impl LocalizationGeneric {
    /// The type byte.
    pub fn type_byte(&self) -> u8 {
        match self {
            LocalizationGeneric::EmergencyStop => TYPE_EMERGENCY_STOP,
            LocalizationGeneric::EmergencyStopWatchdog => TYPE_EMERGENCY_STOP_WATCHDOG,
            LocalizationGeneric::ExternalPose(_) => TYPE_EXT_POSE,
            LocalizationGeneric::PackedPoses(_) => TYPE_EXT_POSE_PACKED,
        }
    }
}

impl Command for LocalizationGeneric {
    const PORT: u8 = port::LOCALIZATION;
    const CHANNEL: u8 = 1;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.type_byte());
        match self {
            LocalizationGeneric::EmergencyStop | LocalizationGeneric::EmergencyStopWatchdog => {}
            LocalizationGeneric::ExternalPose(p) => {
                for v in p.position.iter().chain(&p.orientation) {
                    w.f32(*v);
                }
            }
            LocalizationGeneric::PackedPoses(pp) => {
                for it in pp.items() {
                    w.u8(it.id);
                    for v in it.position {
                        w.i16(quantize_milli(v));
                    }
                    w.u32(quat::compress(it.orientation));
                }
            }
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "generic localization packet")?;
        let mut r = Reader::new(packet.data(), "generic localization packet");
        let msg = match r.u8()? {
            TYPE_EMERGENCY_STOP => LocalizationGeneric::EmergencyStop,
            TYPE_EMERGENCY_STOP_WATCHDOG => LocalizationGeneric::EmergencyStopWatchdog,
            TYPE_EXT_POSE => {
                let mut v = [0f32; 7];
                for x in v.iter_mut() {
                    *x = r.f32()?;
                }
                LocalizationGeneric::ExternalPose(ExternalPose {
                    position: [v[0], v[1], v[2]],
                    orientation: [v[3], v[4], v[5], v[6]],
                })
            }
            TYPE_EXT_POSE_PACKED => {
                let rest = r.remaining().len();
                let n = rest / POSE_ITEM_LEN;
                if rest % POSE_ITEM_LEN != 0 || n > POSES_PER_PACKET {
                    return Err(DecodeError::Length {
                        what: "packed external poses",
                        expected: 1 + (n * POSE_ITEM_LEN).min(POSES_PER_PACKET * POSE_ITEM_LEN),
                        got: packet.data_len(),
                    });
                }
                let mut items = [ZERO_POSE; POSES_PER_PACKET];
                for it in items.iter_mut().take(n) {
                    *it = read_pose_item(&mut r)?;
                }
                LocalizationGeneric::PackedPoses(PackedPoses {
                    items,
                    len: n as u8,
                })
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

impl Describe for LocalizationGeneric {
    fn kind(&self) -> &'static str {
        match self {
            LocalizationGeneric::EmergencyStop => "emergency_stop",
            LocalizationGeneric::EmergencyStopWatchdog => "emergency_stop_watchdog",
            LocalizationGeneric::ExternalPose(_) => "external_pose",
            LocalizationGeneric::PackedPoses(_) => "packed_external_poses",
        }
    }

    fn fields(&self) -> Vec<Field> {
        let mut v = Vec::new();
        match self {
            LocalizationGeneric::EmergencyStop | LocalizationGeneric::EmergencyStopWatchdog => {}
            LocalizationGeneric::ExternalPose(p) => {
                si_fields(&mut v, p.position);
                quat_fields(&mut v, p.orientation);
            }
            LocalizationGeneric::PackedPoses(pp) => {
                for it in pp.items() {
                    v.push(Field::new("id", Value::Int(i64::from(it.id))));
                    si_fields(&mut v, it.position);
                    quat_fields(&mut v, it.orientation);
                }
            }
        }
        v
    }
}

/// Pack `(id, position)` pairs into the fewest channel-2 packets (4 per packet, input order).
pub fn pack_positions<I>(items: I) -> Vec<PackedPositions>
where
    I: IntoIterator<Item = (u8, [f32; 3])>,
{
    let mut out = Vec::new();
    let mut cur = PackedPositions {
        items: [ZERO_POSITION; POSITIONS_PER_PACKET],
        len: 0,
    };
    for (id, position) in items {
        if cur.len as usize == POSITIONS_PER_PACKET {
            out.push(cur);
            cur.items = [ZERO_POSITION; POSITIONS_PER_PACKET];
            cur.len = 0;
        }
        cur.items[cur.len as usize] = PackedPosition { id, position };
        cur.len += 1;
    }
    if cur.len > 0 {
        out.push(cur);
    }
    out
}

/// Pack `(id, position, orientation)` triples into the fewest channel-1 type-9 packets
/// (2 per packet, input order).
pub fn pack_poses<I>(items: I) -> Vec<LocalizationGeneric>
where
    I: IntoIterator<Item = (u8, [f32; 3], [f32; 4])>,
{
    let mut out = Vec::new();
    let mut cur = PackedPoses {
        items: [ZERO_POSE; POSES_PER_PACKET],
        len: 0,
    };
    for (id, position, orientation) in items {
        if cur.len as usize == POSES_PER_PACKET {
            out.push(LocalizationGeneric::PackedPoses(cur));
            cur.items = [ZERO_POSE; POSES_PER_PACKET];
            cur.len = 0;
        }
        cur.items[cur.len as usize] = PackedPose {
            id,
            position,
            orientation,
        };
        cur.len += 1;
    }
    if cur.len > 0 {
        out.push(LocalizationGeneric::PackedPoses(cur));
    }
    out
}

/// [`pack_positions`], encoded: the packets to broadcast, fewest possible.
pub fn position_packets<I>(items: I) -> Vec<Packet>
where
    I: IntoIterator<Item = (u8, [f32; 3])>,
{
    pack_positions(items).iter().map(Command::encode).collect()
}

/// [`pack_poses`], encoded: the packets to broadcast, fewest possible.
pub fn pose_packets<I>(items: I) -> Vec<Packet>
where
    I: IntoIterator<Item = (u8, [f32; 3], [f32; 4])>,
{
    pack_poses(items).iter().map(Command::encode).collect()
}

/// What the Crazyflie with `id` takes from a packed-position packet (port 6 channel 2): the
/// first item with its id, counting `size / 7` items and ignoring trailing bytes, as the
/// firmware does. `Ok(None)` when its id is absent (the others go to peer localization).
pub fn find_packed_position(
    packet: &Packet,
    id: u8,
) -> Result<Option<PackedPosition>, DecodeError> {
    PackedPositions::check_port(packet, "packed external positions")?;
    let d = packet.data();
    let mut r = Reader::new(d, "packed external positions");
    for _ in 0..d.len() / POSITION_ITEM_LEN {
        let it = read_position_item(&mut r)?;
        if it.id == id {
            return Ok(Some(it));
        }
    }
    Ok(None)
}

/// What the Crazyflie with `id` takes from a packed-pose packet (port 6 channel 1 type 9):
/// counts `(size − 1) / 11` items, as the firmware does.
pub fn find_packed_pose(packet: &Packet, id: u8) -> Result<Option<PackedPose>, DecodeError> {
    LocalizationGeneric::check_port(packet, "packed external poses")?;
    let d = packet.data();
    let mut r = Reader::new(d, "packed external poses");
    let ty = r.u8()?;
    if ty != TYPE_EXT_POSE_PACKED {
        return Err(DecodeError::UnknownType {
            port: port::LOCALIZATION,
            channel: 1,
            byte: ty,
        });
    }
    for _ in 0..d.len().saturating_sub(1) / POSE_ITEM_LEN {
        let it = read_pose_item(&mut r)?;
        if it.id == id {
            return Ok(Some(it));
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect()
    }

    #[test]
    fn vectors_9_2() {
        // #22
        let p = ExternalPosition {
            position: [1.0, 2.0, 3.0],
        };
        assert_eq!(
            p.encode().to_vec(),
            hex("6C 00 00 80 3f 00 00 00 40 00 00 40 40")
        );
        assert_eq!(ExternalPosition::decode(&p.encode()), Ok(p));
        // #23
        let pose = LocalizationGeneric::ExternalPose(ExternalPose {
            position: [1.0, 2.0, 3.0],
            orientation: [0.0, 0.0, 0.0, 1.0],
        });
        assert_eq!(
            pose.encode().to_vec(),
            hex(
                "6D 08 00 00 80 3f 00 00 00 40 00 00 40 40 00 00 00 00 00 00 00 00 00 00 00 00 00 00 80 3f"
            )
        );
        assert_eq!(LocalizationGeneric::decode(&pose.encode()), Ok(pose));
        // #27
        let e = LocalizationGeneric::EmergencyStop;
        assert_eq!(e.encode().to_vec(), hex("6D 03"));
        assert_eq!(LocalizationGeneric::decode(&e.encode()), Ok(e));
        assert_eq!(
            LocalizationGeneric::EmergencyStopWatchdog.encode().to_vec(),
            hex("6D 04")
        );
    }

    #[test]
    fn vectors_9_3() {
        let packed = pack_positions([(0x01, [1.0, -0.5, 0.75]), (0x02, [0.0, 0.0, 0.3])]);
        assert_eq!(packed.len(), 1);
        let p = packed[0].encode();
        assert_eq!(
            p.to_vec(),
            hex("6E 01 e8 03 0c fe ee 02 02 00 00 00 00 2c 01")
        );
        assert_eq!(PackedPositions::decode(&p), Ok(packed[0]));
        let poses = pack_poses([(0x01, [1.0, -0.5, 0.75], [0.0, 0.0, 0.0, 1.0])]);
        let p = poses[0].encode();
        assert_eq!(p.to_vec(), hex("6D 09 01 e8 03 0c fe ee 02 00 00 00 c0"));
        assert_eq!(LocalizationGeneric::decode(&p), Ok(poses[0]));
    }

    #[test]
    fn id_and_lookup() {
        assert_eq!(id_from_address(0xE7E7E7E701), 0x01);
        assert_eq!(id_from_address(0xE7E7E7E7E7), 0xE7);
        let p = pack_positions([(1, [1.0, 2.0, 3.0]), (7, [-1.0, 0.5, 0.25])])[0].encode();
        assert_eq!(
            find_packed_position(&p, 7),
            Ok(Some(PackedPosition {
                id: 7,
                position: [-1.0, 0.5, 0.25]
            }))
        );
        assert_eq!(find_packed_position(&p, 3), Ok(None));
        // Trailing bytes are ignored by the firmware's size/7 count (but refused by decode).
        let mut raw = p.to_vec();
        raw.extend_from_slice(&[7, 0, 0]);
        let p2 = Packet::try_from(&raw[..]).unwrap();
        assert!(find_packed_position(&p2, 7).unwrap().is_some());
        assert!(matches!(
            PackedPositions::decode(&p2),
            Err(DecodeError::Length { .. })
        ));
        let poses = pack_poses([
            (1, [0.0; 3], [0.0, 0.0, 0.0, 1.0]),
            (2, [1.0, 1.0, 1.0], [0.5, 0.5, 0.5, 0.5]),
        ]);
        let pp = poses[0].encode();
        assert_eq!(pp.data_len(), 23);
        let got = find_packed_pose(&pp, 2).unwrap().unwrap();
        assert_eq!(got.position, [1.0, 1.0, 1.0]);
        assert!(got.orientation.iter().all(|q| (q - 0.5).abs() < 2e-3));
        assert_eq!(find_packed_pose(&pp, 9), Ok(None));
        assert!(find_packed_pose(&LocalizationGeneric::EmergencyStop.encode(), 1).is_err());
        assert!(find_packed_pose(&p, 1).is_err());
    }

    #[test]
    fn packer_is_minimal() {
        for n in 0..12usize {
            let items = (0..n).map(|i| (i as u8, [i as f32, 0.0, 0.0]));
            let pk = pack_positions(items);
            assert_eq!(pk.len(), n.div_ceil(4));
            let ids: Vec<u8> = pk
                .iter()
                .flat_map(|p| p.items().iter().map(|i| i.id))
                .collect();
            assert_eq!(ids, (0..n as u8).collect::<Vec<_>>());
            let poses = pack_poses((0..n).map(|i| (i as u8, [0.0; 3], [0.0, 0.0, 0.0, 1.0])));
            assert_eq!(poses.len(), n.div_ceil(2));
            let pk = position_packets((0..n).map(|i| (i as u8, [0.0; 3])));
            assert_eq!(pk.len(), n.div_ceil(4));
            assert!(pk.iter().all(|p| p.to_vec()[0] == 0x6E));
            let pk = pose_packets((0..n).map(|i| (i as u8, [0.0; 3], [0.0, 0.0, 0.0, 1.0])));
            assert_eq!(pk.len(), n.div_ceil(2));
            assert!(pk.iter().all(|p| p.to_vec()[0] == 0x6D && p.data()[0] == 9));
            // Each Crazyflie finds its own entry in exactly one packet.
            for id in 0..n as u8 {
                let hits = pk
                    .iter()
                    .filter(|p| find_packed_pose(p, id).unwrap().is_some())
                    .count();
                assert_eq!(hits, 1);
            }
        }
        assert_eq!(
            PackedPositions::new(&[ZERO_POSITION; 5]),
            Err(LocalizationError::TooManyItems { max: 4, got: 5 })
        );
        assert!(PackedPoses::new(&[ZERO_POSE; 3]).is_err());
    }

    fn unit_quat() -> impl Strategy<Value = [f32; 4]> {
        prop::array::uniform4(-1.0f32..1.0).prop_filter_map("non-degenerate", |v| {
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            (n > 1e-3).then(|| [v[0] / n, v[1] / n, v[2] / n, v[3] / n])
        })
    }

    proptest! {
        #[test]
        fn packed_positions_round_trip(items in prop::collection::vec((any::<u8>(), prop::array::uniform3(-32.0f32..32.0)), 0..10)) {
            for pk in pack_positions(items.iter().copied()) {
                let p = pk.encode();
                prop_assert_eq!(p.data_len(), pk.items().len() * 7);
                let d = PackedPositions::decode(&p).unwrap();
                for (a, b) in pk.items().iter().zip(d.items()) {
                    prop_assert_eq!(a.id, b.id);
                    for k in 0..3 {
                        prop_assert!((a.position[k] - b.position[k]).abs() <= 1.0e-3 + 1e-6);
                    }
                    prop_assert_eq!(find_packed_position(&p, a.id).unwrap().map(|x| x.id), Some(a.id));
                }
                prop_assert_eq!(d.encode(), p);
            }
        }

        #[test]
        fn packed_poses_round_trip(items in prop::collection::vec((any::<u8>(), prop::array::uniform3(-32.0f32..32.0), unit_quat()), 0..6)) {
            for pk in pack_poses(items.iter().copied()) {
                let p = pk.encode();
                let d = LocalizationGeneric::decode(&p).unwrap();
                if let (LocalizationGeneric::PackedPoses(a), LocalizationGeneric::PackedPoses(b)) = (pk, d) {
                    prop_assert_eq!(a.items().len(), b.items().len());
                    for (x, y) in a.items().iter().zip(b.items()) {
                        prop_assert_eq!(x.id, y.id);
                        let dot: f32 = x.orientation.iter().zip(&y.orientation).map(|(u, v)| u * v).sum();
                        prop_assert!(dot.abs() > 0.999);
                    }
                } else {
                    prop_assert!(false, "wrong variant");
                }
            }
        }

        #[test]
        fn ext_round_trip(v in prop::array::uniform7(any::<f32>().prop_filter("nan", |x| !x.is_nan()))) {
            let p = ExternalPosition { position: [v[0], v[1], v[2]] };
            prop_assert_eq!(ExternalPosition::decode(&p.encode()), Ok(p));
            let q = LocalizationGeneric::ExternalPose(ExternalPose { position: [v[0], v[1], v[2]], orientation: [v[3], v[4], v[5], v[6]] });
            prop_assert_eq!(LocalizationGeneric::decode(&q.encode()), Ok(q));
        }

        #[test]
        fn decode_arbitrary_never_panics(bytes in crate::decode::strategies::raw_packet(&[(6, 0), (6, 1), (6, 2)]), id in any::<u8>()) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                if let Ok(m) = ExternalPosition::decode(&p) { let _ = m.fields(); }
                if let Ok(m) = PackedPositions::decode(&p) {
                    prop_assert_eq!(m.encode().data_len(), p.data_len());
                    let _ = m.fields();
                }
                if let Ok(m) = LocalizationGeneric::decode(&p) {
                    prop_assert_eq!(m.encode().data_len(), p.data_len());
                    let _ = m.fields();
                }
                let _ = find_packed_position(&p, id);
                let _ = find_packed_pose(&p, id);
            }
        }
    }
}
