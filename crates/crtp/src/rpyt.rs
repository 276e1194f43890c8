//! Port 3 channel 0: the legacy roll/pitch/yaw/thrust setpoint, and the firmware's thrust lock.
//!
//! Source: crazyflie-firmware: src/modules/src/crtp_commander_rpyt.c (packet struct, thrust
//! rules, flight-mode parameters); cflib: crazyflie/commander.py `send_setpoint`.
//!
//! The four fields are taken as the firmware reads them in its default flight mode (roll and
//! pitch angles, yaw a rate). The `flightmode.*` parameters change their meaning (rate mode,
//! position hold, position set); that interpretation belongs to the simulator, not the codec.

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::packet::{Packet, port};
use crate::setpoint::writer_packet;
use crate::wire::{Reader, Writer};

/// Raw thrust below which the firmware commands zero thrust (`MIN_THRUST`).
pub const MIN_THRUST: u16 = 1000;
/// Raw thrust the firmware caps at (`MAX_THRUST`).
pub const MAX_THRUST: u16 = 60000;

/// Legacy RPYT setpoint, 14 data bytes: `roll f32 | pitch f32 | yaw f32 | thrust u16`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RpytSetpoint {
    /// roll angle, deg, as the firmware reads it
    pub roll: f32,
    /// pitch angle, deg, as the firmware reads it (cflib sends minus its argument)
    pub pitch: f32,
    /// yaw rate, deg/s, as sent; the default rate mode of current firmware negates it
    /// ("legacy rate input is inverted"; older firmware passed it through)
    pub yaw: f32,
    /// raw thrust 0..=65535; the firmware zeroes values below 1000 and caps at 60000
    pub thrust: u16,
}

impl RpytSetpoint {
    /// cflib `Commander.send_setpoint(roll, pitch, yawrate, thrust)`: sends `-pitch` (cflib's
    /// client-side x-mode is not modelled). Angles deg, yaw rate deg/s, thrust raw.
    pub fn from_cflib(roll: f32, pitch: f32, yawrate: f32, thrust: u16) -> RpytSetpoint {
        RpytSetpoint {
            roll,
            pitch: -pitch,
            yaw: yawrate,
            thrust,
        }
    }
}

impl Command for RpytSetpoint {
    const PORT: u8 = port::SETPOINT;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.f32(self.roll)
            .f32(self.pitch)
            .f32(self.yaw)
            .u16(self.thrust);
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "legacy RPYT setpoint")?;
        let mut r = Reader::new(packet.data(), "legacy RPYT setpoint");
        let sp = RpytSetpoint {
            roll: r.f32()?,
            pitch: r.f32()?,
            yaw: r.f32()?,
            thrust: r.u16()?,
        };
        r.finish()?;
        Ok(sp)
    }
}

impl Describe for RpytSetpoint {
    fn kind(&self) -> &'static str {
        "rpyt"
    }

    fn fields(&self) -> Vec<Field> {
        vec![
            Field::with_unit("roll", f64::from(self.roll), "deg"),
            Field::with_unit("pitch", f64::from(self.pitch), "deg"),
            Field::with_unit("yaw", f64::from(self.yaw), "deg/s"),
            Field::new("thrust", Value::Int(i64::from(self.thrust))),
        ]
    }
}

/// Commander priorities, lowest first (crazyflie-firmware: src/modules/interface/commander.h).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum CommanderPriority {
    /// 0: no source; also the level after notify-setpoints-stop or a timeout.
    Disable,
    /// 1: the high-level commander.
    HighLevel,
    /// 2: CRTP setpoints (ports 3 and 7).
    Crtp,
    /// 3: an external receiver (CPPM, S-bus).
    ExtRx,
}

/// The firmware's thrust lock for port-3 setpoints, as a pure state machine.
///
/// Rules, applied per received packet in this order (crazyflie-firmware:
/// src/modules/src/crtp_commander_rpyt.c `crtpCommanderRpytDecodeSetpoint`):
/// 1. if the commander's active priority is DISABLE, lock;
/// 2. if the packet's thrust is 0, unlock (so a zero packet unlocks itself);
/// 3. commanded thrust = 0 if locked or raw < [`MIN_THRUST`], else `min(raw, MAX_THRUST)`.
///
/// The lock starts engaged. It protects against a joystick that is not at zero when a link
/// comes up, or comes back after the commander timed out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ThrustLock {
    locked: bool,
}

impl Default for ThrustLock {
    fn default() -> Self {
        ThrustLock::new()
    }
}

impl ThrustLock {
    /// A lock in its boot state (locked).
    pub const fn new() -> ThrustLock {
        ThrustLock { locked: true }
    }

    /// True while thrust is forced to zero.
    pub const fn is_locked(&self) -> bool {
        self.locked
    }

    /// Feed one received setpoint's raw thrust, with the commander priority active when it
    /// arrived; returns the thrust the firmware commands (raw units, 0..=60000).
    pub fn apply(&mut self, raw_thrust: u16, active_priority: CommanderPriority) -> u16 {
        if active_priority == CommanderPriority::Disable {
            self.locked = true;
        }
        if raw_thrust == 0 {
            self.locked = false;
        }
        if self.locked || raw_thrust < MIN_THRUST {
            0
        } else {
            raw_thrust.min(MAX_THRUST)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn vector_9_2_1() {
        let sp = RpytSetpoint::from_cflib(1.0, 2.0, 3.0, 40000);
        let p = sp.encode();
        assert_eq!(
            p.to_vec(),
            [
                0x3C, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0xc0, 0x00, 0x00, 0x40, 0x40, 0x40,
                0x9c
            ]
        );
        assert_eq!(RpytSetpoint::decode(&p), Ok(sp));
    }

    #[test]
    fn decode_checks_port_and_length() {
        let mut d = RpytSetpoint::from_cflib(0.0, 0.0, 0.0, 0).encode().to_vec();
        d.push(0);
        let p = Packet::try_from(&d[..]).unwrap();
        assert!(matches!(
            RpytSetpoint::decode(&p),
            Err(DecodeError::Length {
                expected: 14,
                got: 15,
                ..
            })
        ));
        let p = Packet::new(3, 1, &[0; 14]).unwrap();
        assert!(matches!(
            RpytSetpoint::decode(&p),
            Err(DecodeError::WrongPort { .. })
        ));
        let p = Packet::new(3, 0, &[0; 13]).unwrap();
        assert!(matches!(
            RpytSetpoint::decode(&p),
            Err(DecodeError::Truncated { .. })
        ));
    }

    #[test]
    fn thrust_lock_rules() {
        use CommanderPriority::*;
        let mut l = ThrustLock::new();
        assert!(l.is_locked());
        // Non-zero thrust at boot is ignored.
        assert_eq!(l.apply(40000, Disable), 0);
        assert!(l.is_locked());
        // One zero packet unlocks (and commands zero).
        assert_eq!(l.apply(0, Disable), 0);
        assert!(!l.is_locked());
        // Once a setpoint is active the priority is CRTP.
        assert_eq!(l.apply(40000, Crtp), 40000);
        assert_eq!(l.apply(999, Crtp), 0);
        assert_eq!(l.apply(1000, Crtp), 1000);
        assert_eq!(l.apply(65535, Crtp), 60000);
        // Commander timed out (priority back to DISABLE): relocks.
        assert_eq!(l.apply(40000, Disable), 0);
        assert!(l.is_locked());
        assert_eq!(l.apply(40000, Crtp), 0);
        assert_eq!(l.apply(0, Crtp), 0);
        assert_eq!(l.apply(30000, HighLevel), 30000);
    }

    proptest! {
        #[test]
        fn round_trip(roll in any::<f32>(), pitch in any::<f32>(), yaw in any::<f32>(), thrust in any::<u16>()) {
            let sp = RpytSetpoint { roll, pitch, yaw, thrust };
            let p = sp.encode();
            let d = RpytSetpoint::decode(&p).unwrap();
            prop_assert_eq!(d.encode(), p);
            prop_assert_eq!(d.thrust, thrust);
        }

        #[test]
        fn decode_arbitrary_never_panics(bytes in crate::decode::strategies::raw_packet(&[(3, 0)])) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                if let Ok(sp) = RpytSetpoint::decode(&p) {
                    prop_assert_eq!(p.data_len(), 14);
                    let _ = sp.fields();
                }
            }
        }

        #[test]
        fn lock_never_exceeds_cap(seq in prop::collection::vec((any::<u16>(), 0u8..4), 0..50)) {
            let mut l = ThrustLock::new();
            let mut seen_zero = false;
            for (t, pr) in seq {
                let pr = [CommanderPriority::Disable, CommanderPriority::HighLevel,
                          CommanderPriority::Crtp, CommanderPriority::ExtRx][pr as usize];
                if pr == CommanderPriority::Disable { seen_zero = false; }
                if t == 0 { seen_zero = true; }
                let out = l.apply(t, pr);
                prop_assert!(out <= MAX_THRUST);
                if !seen_zero { prop_assert_eq!(out, 0); }
                prop_assert_eq!(l.is_locked(), !seen_zero);
            }
        }
    }
}
