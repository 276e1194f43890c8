//! Port 7: generic setpoints (channel 0) and the setpoint meta command (channel 1).
//!
//! Source: crazyflie-firmware: src/modules/src/crtp_commander_generic.c (decoders, packet
//! structs), src/modules/src/crtp_commander.c (meta commands); cflib: crazyflie/commander.py
//! (which type is sent for which protocol version).
//!
//! Units: every field holds exactly the `f32` the wire carries, so `decode(encode(x)) == x`
//! bit for bit. Lengths are SI (m, m/s); attitude angles and yaw rates are degrees and deg/s,
//! because that is what the firmware reads. The full-state setpoint is the exception: its wire
//! format is integer mm, mm/s, mm/s², mrad/s and a compressed quaternion, and
//! [`FullState`] holds SI values that are quantised on encode.

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::packet::{Packet, port};
use crate::quat;
use crate::wire::{Reader, Writer};
use thiserror::Error;

/// Most auxiliary channels a CPPM emulation packet may carry (`MAX_AUX_RC_CHANNELS`).
pub const CPPM_MAX_AUX: usize = 10;

/// Build a packet from bytes whose layout this crate guarantees (length, port, channel).
///
/// Every encoder in the crate goes through here. The error branch is unreachable for the
/// layouts we build (property-tested per module); in release it degrades to the harmless null
/// packet rather than a panic, in debug builds it fails loudly.
pub(crate) fn checked_packet(port: u8, channel: u8, data: &[u8]) -> Packet {
    match Packet::new(port, channel, data) {
        Ok(p) => p,
        Err(e) => {
            debug_assert!(false, "encoder built an invalid packet: {e}");
            Packet::NULL
        }
    }
}

/// Finish a writer into a packet (see [`checked_packet`]).
pub(crate) fn writer_packet(w: &Writer, port: u8, channel: u8) -> Packet {
    match w.packet(port, channel) {
        Ok(p) => p,
        Err(e) => {
            debug_assert!(false, "encoder built an invalid packet: {e}");
            Packet::NULL
        }
    }
}

/// Why a setpoint could not be built.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum SetpointError {
    /// More auxiliary CPPM channels than the firmware's packet holds.
    #[error("CPPM emulation carries at most 10 aux channels, got {0}")]
    TooManyAux(usize),
}

/// CPPM (RC transmitter) channel values, in microseconds of pulse width (1000..=2000, centre
/// 1500); the firmware scales them with the `cppm.*` parameters and inverts roll/pitch/yaw.
///
/// Auxiliary channel 0 below 1500 selects rate mode. The aux list is bounded by construction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CppmChannels {
    /// roll channel, µs pulse width
    pub roll: u16,
    /// pitch channel, µs pulse width
    pub pitch: u16,
    /// yaw channel, µs pulse width
    pub yaw: u16,
    /// thrust channel, µs pulse width (1000 = no thrust, 2000 = full)
    pub thrust: u16,
    aux: [u16; CPPM_MAX_AUX],
    num_aux: u8,
}

impl CppmChannels {
    /// Channels with `aux` auxiliary values (at most [`CPPM_MAX_AUX`]).
    pub fn new(
        roll: u16,
        pitch: u16,
        yaw: u16,
        thrust: u16,
        aux: &[u16],
    ) -> Result<CppmChannels, SetpointError> {
        if aux.len() > CPPM_MAX_AUX {
            return Err(SetpointError::TooManyAux(aux.len()));
        }
        let mut a = [0u16; CPPM_MAX_AUX];
        a[..aux.len()].copy_from_slice(aux);
        Ok(CppmChannels {
            roll,
            pitch,
            yaw,
            thrust,
            aux: a,
            num_aux: aux.len() as u8,
        })
    }

    /// The auxiliary channel values, µs pulse width.
    pub fn aux(&self) -> &[u16] {
        &self.aux[..self.num_aux as usize]
    }
}

/// Full-state setpoint (type 6) in SI units.
///
/// Encoding quantises each linear value to mm, mm/s, mm/s² and each rate to mrad/s by
/// truncation toward zero, like cflib's `int(v * 1000)`; two deviations from cflib: values are
/// clamped to the `i16` range (cflib's `struct.pack` raises instead), and a product within one
/// `f32` rounding step of a whole number is taken as that number, because the `f32` nearest a
/// decimal such as 0.7 lies just below it while cflib computes with the exact double (so 0.7 m
/// gives 700 mm here as in cflib, and decoding then re-encoding is lossless). Range ±32.767.
/// The orientation goes through [`quat::compress`] (about 1e-3 per component).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FullState {
    /// position x, y, z, m, world frame (ENU, z up)
    pub position: [f32; 3],
    /// velocity, m/s, world frame
    pub velocity: [f32; 3],
    /// acceleration, m/s², world frame
    pub acceleration: [f32; 3],
    /// attitude as a unit quaternion `[x, y, z, w]`, body to world
    pub orientation: [f32; 4],
    /// angular rates roll, pitch, yaw, rad/s, body frame (the wire carries mrad/s; cflib's
    /// docstring says deg/s but its `int(v * 1000)` makes its arguments rad/s)
    pub angular_rate: [f32; 3],
}

/// Quantise an SI value to thousandths as an `i16` (see [`FullState`]).
pub fn quantize_milli(v: f32) -> i16 {
    let x = f64::from(v) * 1000.0;
    if x.is_nan() {
        return 0;
    }
    let r = x.round();
    // One f32 rounding step of the input, scaled: |x| * 2^-23.
    let q = if (x - r).abs() <= x.abs() * f64::from(f32::EPSILON) {
        r
    } else {
        x.trunc()
    };
    q.clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

fn milli_to_si(v: i16) -> f32 {
    f32::from(v) / 1000.0
}

/// A generic setpoint, port 7 channel 0: one variant per firmware type byte 0..=11.
///
/// Legacy types 1, 2 and 5 make the firmware negate the yaw rate; 8, 9 and 10 (protocol ≥ 9)
/// use it as sent. Use the constructors to get cflib's choice for a protocol version.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GenericSetpoint {
    /// Type 0: all modes off, motors stop.
    Stop,
    /// Type 1: world-frame velocity; the firmware negates `yawrate`.
    VelocityWorldLegacy {
        /// velocity x, m/s, world frame
        vx: f32,
        /// velocity y, m/s, world frame
        vy: f32,
        /// velocity z, m/s, world frame (z up)
        vz: f32,
        /// yaw rate as sent, deg/s (the vehicle turns at minus this)
        yawrate: f32,
    },
    /// Type 2: attitude and absolute height; the firmware negates `yawrate`.
    ZDistanceLegacy {
        /// roll angle, deg
        roll: f32,
        /// pitch angle, deg
        pitch: f32,
        /// yaw rate as sent, deg/s (the vehicle turns at minus this)
        yawrate: f32,
        /// height, m, world frame
        z: f32,
    },
    /// Type 3: CPPM emulation.
    Cppm(CppmChannels),
    /// Type 4: attitude plus vertical velocity.
    AltHold {
        /// roll angle, deg (the firmware's struct comment says rad, but the value lands in the
        /// attitude setpoint, which is degrees)
        roll: f32,
        /// pitch angle, deg (see `roll`)
        pitch: f32,
        /// yaw rate, deg/s
        yawrate: f32,
        /// vertical velocity, m/s, world frame
        vz: f32,
    },
    /// Type 5: body-frame velocity and absolute height; the firmware negates `yawrate`.
    HoverLegacy {
        /// velocity x, m/s, body frame (yaw-aligned)
        vx: f32,
        /// velocity y, m/s, body frame
        vy: f32,
        /// yaw rate as sent, deg/s (the vehicle turns at minus this)
        yawrate: f32,
        /// height, m, world frame
        z: f32,
    },
    /// Type 6: full state (quantised, see [`FullState`]).
    FullState(FullState),
    /// Type 7: absolute position and yaw.
    Position {
        /// x, m, world frame
        x: f32,
        /// y, m, world frame
        y: f32,
        /// z, m, world frame (z up)
        z: f32,
        /// yaw, deg, absolute, world frame
        yaw: f32,
    },
    /// Type 8 (protocol ≥ 9): world-frame velocity, yaw rate used as sent.
    VelocityWorld {
        /// velocity x, m/s, world frame
        vx: f32,
        /// velocity y, m/s, world frame
        vy: f32,
        /// velocity z, m/s, world frame (z up)
        vz: f32,
        /// yaw rate, deg/s
        yawrate: f32,
    },
    /// Type 9 (protocol ≥ 9): attitude and absolute height.
    ZDistance {
        /// roll angle, deg
        roll: f32,
        /// pitch angle, deg
        pitch: f32,
        /// yaw rate, deg/s
        yawrate: f32,
        /// height, m, world frame
        z: f32,
    },
    /// Type 10 (protocol ≥ 9): body-frame velocity and absolute height.
    Hover {
        /// velocity x, m/s, body frame (yaw-aligned)
        vx: f32,
        /// velocity y, m/s, body frame
        vy: f32,
        /// yaw rate, deg/s
        yawrate: f32,
        /// height, m, world frame
        z: f32,
    },
    /// Type 11 (firmware ≥ 2025.09): manual attitude or rate control with raw thrust.
    Manual {
        /// roll, deg (angle mode) or deg/s (rate mode)
        roll: f32,
        /// pitch, deg or deg/s, as the firmware reads it (cflib negates its argument)
        pitch: f32,
        /// yaw rate, deg/s
        yawrate: f32,
        /// raw thrust, 0..=65535
        thrust: u16,
        /// true: roll and pitch are rates
        rate: bool,
    },
}

impl GenericSetpoint {
    /// The type byte of this setpoint.
    pub fn type_byte(&self) -> u8 {
        match self {
            GenericSetpoint::Stop => 0,
            GenericSetpoint::VelocityWorldLegacy { .. } => 1,
            GenericSetpoint::ZDistanceLegacy { .. } => 2,
            GenericSetpoint::Cppm(_) => 3,
            GenericSetpoint::AltHold { .. } => 4,
            GenericSetpoint::HoverLegacy { .. } => 5,
            GenericSetpoint::FullState(_) => 6,
            GenericSetpoint::Position { .. } => 7,
            GenericSetpoint::VelocityWorld { .. } => 8,
            GenericSetpoint::ZDistance { .. } => 9,
            GenericSetpoint::Hover { .. } => 10,
            GenericSetpoint::Manual { .. } => 11,
        }
    }

    /// cflib `send_stop_setpoint`.
    pub fn stop() -> GenericSetpoint {
        GenericSetpoint::Stop
    }

    /// cflib `send_velocity_world_setpoint`: type 8 for protocol ≥ 9, else legacy type 1 with
    /// the yaw rate negated (same motion either way). Velocities m/s world frame, yaw rate deg/s.
    pub fn velocity_world(
        vx: f32,
        vy: f32,
        vz: f32,
        yawrate: f32,
        protocol_version: u8,
    ) -> GenericSetpoint {
        if protocol_version >= 9 {
            GenericSetpoint::VelocityWorld {
                vx,
                vy,
                vz,
                yawrate,
            }
        } else {
            GenericSetpoint::VelocityWorldLegacy {
                vx,
                vy,
                vz,
                yawrate: -yawrate,
            }
        }
    }

    /// cflib `send_zdistance_setpoint`: type 9 for protocol ≥ 9, else type 2 with negated yaw
    /// rate. Roll/pitch deg, yaw rate deg/s, height m.
    pub fn z_distance(
        roll: f32,
        pitch: f32,
        yawrate: f32,
        z: f32,
        protocol_version: u8,
    ) -> GenericSetpoint {
        if protocol_version >= 9 {
            GenericSetpoint::ZDistance {
                roll,
                pitch,
                yawrate,
                z,
            }
        } else {
            GenericSetpoint::ZDistanceLegacy {
                roll,
                pitch,
                yawrate: -yawrate,
                z,
            }
        }
    }

    /// cflib `send_hover_setpoint`: type 10 for protocol ≥ 9, else type 5 with negated yaw
    /// rate. Velocities m/s body frame, yaw rate deg/s, height m.
    pub fn hover(vx: f32, vy: f32, yawrate: f32, z: f32, protocol_version: u8) -> GenericSetpoint {
        if protocol_version >= 9 {
            GenericSetpoint::Hover { vx, vy, yawrate, z }
        } else {
            GenericSetpoint::HoverLegacy {
                vx,
                vy,
                yawrate: -yawrate,
                z,
            }
        }
    }

    /// cflib `send_position_setpoint`: position m world frame, yaw deg.
    pub fn position(x: f32, y: f32, z: f32, yaw: f32) -> GenericSetpoint {
        GenericSetpoint::Position { x, y, z, yaw }
    }

    /// cflib `send_full_state_setpoint` (rates in rad/s, see [`FullState`]).
    pub fn full_state(state: FullState) -> GenericSetpoint {
        GenericSetpoint::FullState(state)
    }

    /// cflib `send_setpoint_manual`: pitch is negated, `thrust_percent` (clamped to 0..=100) maps
    /// to raw thrust `10001 + p/100 · (60000 − 10001)`, truncated. Angles deg or deg/s.
    pub fn manual(
        roll: f32,
        pitch: f32,
        yawrate: f32,
        thrust_percent: f32,
        rate: bool,
    ) -> GenericSetpoint {
        let p = if thrust_percent.is_nan() {
            0.0
        } else {
            f64::from(thrust_percent).clamp(0.0, 100.0)
        };
        let thrust = (10001.0 + p / 100.0 * (60000.0 - 10001.0)) as u16;
        GenericSetpoint::Manual {
            roll,
            pitch: -pitch,
            yawrate,
            thrust,
            rate,
        }
    }
}

fn write4(w: &mut Writer, v: [f32; 4]) {
    for x in v {
        w.f32(x);
    }
}

fn read4(r: &mut Reader<'_>) -> Result<[f32; 4], DecodeError> {
    Ok([r.f32()?, r.f32()?, r.f32()?, r.f32()?])
}

impl Command for GenericSetpoint {
    const PORT: u8 = port::SETPOINT_GENERIC;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.type_byte());
        match *self {
            GenericSetpoint::Stop => {}
            GenericSetpoint::VelocityWorldLegacy {
                vx,
                vy,
                vz,
                yawrate,
            }
            | GenericSetpoint::VelocityWorld {
                vx,
                vy,
                vz,
                yawrate,
            } => write4(&mut w, [vx, vy, vz, yawrate]),
            GenericSetpoint::ZDistanceLegacy {
                roll,
                pitch,
                yawrate,
                z,
            }
            | GenericSetpoint::ZDistance {
                roll,
                pitch,
                yawrate,
                z,
            } => write4(&mut w, [roll, pitch, yawrate, z]),
            GenericSetpoint::Cppm(c) => {
                w.u8(c.num_aux);
                w.u16(c.roll).u16(c.pitch).u16(c.yaw).u16(c.thrust);
                for &a in c.aux() {
                    w.u16(a);
                }
            }
            GenericSetpoint::AltHold {
                roll,
                pitch,
                yawrate,
                vz,
            } => write4(&mut w, [roll, pitch, yawrate, vz]),
            GenericSetpoint::HoverLegacy { vx, vy, yawrate, z }
            | GenericSetpoint::Hover { vx, vy, yawrate, z } => write4(&mut w, [vx, vy, yawrate, z]),
            GenericSetpoint::FullState(s) => {
                for v in s.position.iter().chain(&s.velocity).chain(&s.acceleration) {
                    w.i16(quantize_milli(*v));
                }
                w.u32(quat::compress(s.orientation));
                for v in s.angular_rate {
                    w.i16(quantize_milli(v));
                }
            }
            GenericSetpoint::Position { x, y, z, yaw } => write4(&mut w, [x, y, z, yaw]),
            GenericSetpoint::Manual {
                roll,
                pitch,
                yawrate,
                thrust,
                rate,
            } => {
                w.f32(roll)
                    .f32(pitch)
                    .f32(yawrate)
                    .u16(thrust)
                    .u8(u8::from(rate));
            }
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "generic setpoint")?;
        let mut r = Reader::new(packet.data(), "generic setpoint");
        let ty = r.u8()?;
        let sp = match ty {
            0 => GenericSetpoint::Stop,
            1 | 8 => {
                let [vx, vy, vz, yawrate] = read4(&mut r)?;
                if ty == 1 {
                    GenericSetpoint::VelocityWorldLegacy {
                        vx,
                        vy,
                        vz,
                        yawrate,
                    }
                } else {
                    GenericSetpoint::VelocityWorld {
                        vx,
                        vy,
                        vz,
                        yawrate,
                    }
                }
            }
            2 | 9 => {
                let [roll, pitch, yawrate, z] = read4(&mut r)?;
                if ty == 2 {
                    GenericSetpoint::ZDistanceLegacy {
                        roll,
                        pitch,
                        yawrate,
                        z,
                    }
                } else {
                    GenericSetpoint::ZDistance {
                        roll,
                        pitch,
                        yawrate,
                        z,
                    }
                }
            }
            3 => {
                // Upper nibble is reserved; the firmware ignores it and so do we.
                let n = (r.u8()? & 0x0F) as usize;
                if n > CPPM_MAX_AUX {
                    return Err(DecodeError::Invalid {
                        what: "cppm setpoint",
                        offset: 1,
                        reason: "more than 10 aux channels",
                    });
                }
                let (roll, pitch, yaw, thrust) = (r.u16()?, r.u16()?, r.u16()?, r.u16()?);
                let mut aux = [0u16; CPPM_MAX_AUX];
                for a in aux.iter_mut().take(n) {
                    *a = r.u16()?;
                }
                GenericSetpoint::Cppm(CppmChannels {
                    roll,
                    pitch,
                    yaw,
                    thrust,
                    aux,
                    num_aux: n as u8,
                })
            }
            4 => {
                let [roll, pitch, yawrate, vz] = read4(&mut r)?;
                GenericSetpoint::AltHold {
                    roll,
                    pitch,
                    yawrate,
                    vz,
                }
            }
            5 | 10 => {
                let [vx, vy, yawrate, z] = read4(&mut r)?;
                if ty == 5 {
                    GenericSetpoint::HoverLegacy { vx, vy, yawrate, z }
                } else {
                    GenericSetpoint::Hover { vx, vy, yawrate, z }
                }
            }
            6 => {
                let mut lin = [0f32; 9];
                for v in lin.iter_mut() {
                    *v = milli_to_si(r.i16()?);
                }
                let orientation = quat::decompress(r.u32()?);
                let angular_rate = [
                    milli_to_si(r.i16()?),
                    milli_to_si(r.i16()?),
                    milli_to_si(r.i16()?),
                ];
                GenericSetpoint::FullState(FullState {
                    position: [lin[0], lin[1], lin[2]],
                    velocity: [lin[3], lin[4], lin[5]],
                    acceleration: [lin[6], lin[7], lin[8]],
                    orientation,
                    angular_rate,
                })
            }
            7 => {
                let [x, y, z, yaw] = read4(&mut r)?;
                GenericSetpoint::Position { x, y, z, yaw }
            }
            11 => {
                let [roll, pitch, yawrate] = [r.f32()?, r.f32()?, r.f32()?];
                let thrust = r.u16()?;
                let off = r.offset();
                let rate = match r.u8()? {
                    0 => false,
                    1 => true,
                    _ => {
                        return Err(DecodeError::Invalid {
                            what: "manual setpoint",
                            offset: off,
                            reason: "rate flag must be 0 or 1",
                        });
                    }
                };
                GenericSetpoint::Manual {
                    roll,
                    pitch,
                    yawrate,
                    thrust,
                    rate,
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
        Ok(sp)
    }
}

fn f(name: &'static str, v: f32, unit: &'static str) -> Field {
    Field::with_unit(name, f64::from(v), unit)
}

fn int(name: &'static str, v: impl Into<i64>) -> Field {
    Field::new(name, Value::Int(v.into()))
}

impl Describe for GenericSetpoint {
    fn kind(&self) -> &'static str {
        match self {
            GenericSetpoint::Stop => "stop",
            GenericSetpoint::VelocityWorldLegacy { .. } => "velocity_world_legacy",
            GenericSetpoint::ZDistanceLegacy { .. } => "z_distance_legacy",
            GenericSetpoint::Cppm(_) => "cppm",
            GenericSetpoint::AltHold { .. } => "alt_hold",
            GenericSetpoint::HoverLegacy { .. } => "hover_legacy",
            GenericSetpoint::FullState(_) => "full_state",
            GenericSetpoint::Position { .. } => "position",
            GenericSetpoint::VelocityWorld { .. } => "velocity_world",
            GenericSetpoint::ZDistance { .. } => "z_distance",
            GenericSetpoint::Hover { .. } => "hover",
            GenericSetpoint::Manual { .. } => "manual",
        }
    }

    fn fields(&self) -> Vec<Field> {
        match *self {
            GenericSetpoint::Stop => vec![],
            GenericSetpoint::VelocityWorldLegacy {
                vx,
                vy,
                vz,
                yawrate,
            }
            | GenericSetpoint::VelocityWorld {
                vx,
                vy,
                vz,
                yawrate,
            } => vec![
                f("vx", vx, "m/s"),
                f("vy", vy, "m/s"),
                f("vz", vz, "m/s"),
                f("yawrate", yawrate, "deg/s"),
            ],
            GenericSetpoint::ZDistanceLegacy {
                roll,
                pitch,
                yawrate,
                z,
            }
            | GenericSetpoint::ZDistance {
                roll,
                pitch,
                yawrate,
                z,
            } => vec![
                f("roll", roll, "deg"),
                f("pitch", pitch, "deg"),
                f("yawrate", yawrate, "deg/s"),
                f("z", z, "m"),
            ],
            GenericSetpoint::Cppm(c) => {
                let mut v = vec![
                    int("num_aux", c.num_aux),
                    int("roll", c.roll),
                    int("pitch", c.pitch),
                    int("yaw", c.yaw),
                    int("thrust", c.thrust),
                ];
                v.extend(c.aux().iter().map(|&a| int("aux", a)));
                v
            }
            GenericSetpoint::AltHold {
                roll,
                pitch,
                yawrate,
                vz,
            } => vec![
                f("roll", roll, "deg"),
                f("pitch", pitch, "deg"),
                f("yawrate", yawrate, "deg/s"),
                f("vz", vz, "m/s"),
            ],
            GenericSetpoint::HoverLegacy { vx, vy, yawrate, z }
            | GenericSetpoint::Hover { vx, vy, yawrate, z } => vec![
                f("vx", vx, "m/s"),
                f("vy", vy, "m/s"),
                f("yawrate", yawrate, "deg/s"),
                f("z", z, "m"),
            ],
            GenericSetpoint::FullState(s) => {
                let [x, y, z] = s.position;
                let [vx, vy, vz] = s.velocity;
                let [ax, ay, az] = s.acceleration;
                let [qx, qy, qz, qw] = s.orientation;
                let [rr, rp, ry] = s.angular_rate;
                vec![
                    f("x", x, "m"),
                    f("y", y, "m"),
                    f("z", z, "m"),
                    f("vx", vx, "m/s"),
                    f("vy", vy, "m/s"),
                    f("vz", vz, "m/s"),
                    f("ax", ax, "m/s^2"),
                    f("ay", ay, "m/s^2"),
                    f("az", az, "m/s^2"),
                    Field::new("qx", Value::Float(f64::from(qx))),
                    Field::new("qy", Value::Float(f64::from(qy))),
                    Field::new("qz", Value::Float(f64::from(qz))),
                    Field::new("qw", Value::Float(f64::from(qw))),
                    f("rate_roll", rr, "rad/s"),
                    f("rate_pitch", rp, "rad/s"),
                    f("rate_yaw", ry, "rad/s"),
                ]
            }
            GenericSetpoint::Position { x, y, z, yaw } => vec![
                f("x", x, "m"),
                f("y", y, "m"),
                f("z", z, "m"),
                f("yaw", yaw, "deg"),
            ],
            GenericSetpoint::Manual {
                roll,
                pitch,
                yawrate,
                thrust,
                rate,
            } => {
                let unit = if rate { "deg/s" } else { "deg" };
                vec![
                    f("roll", roll, unit),
                    f("pitch", pitch, unit),
                    f("yawrate", yawrate, "deg/s"),
                    int("thrust", thrust),
                    Field::new("rate", Value::Bool(rate)),
                ]
            }
        }
    }
}

/// Port 7 channel 1 type 0: hand control back to the high-level commander.
///
/// Drops the commander priority so the next HL command starts from the current state
/// (crazyflie-firmware: src/modules/src/crtp_commander.c, commander.c). Exactly 4 data bytes
/// after the type byte (asserted by the firmware).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NotifySetpointsStop {
    /// how long the last setpoint stays valid, ms (current firmware ignores it)
    pub remain_valid_ms: u32,
}

impl Command for NotifySetpointsStop {
    const PORT: u8 = port::SETPOINT_GENERIC;
    const CHANNEL: u8 = 1;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(0).u32(self.remain_valid_ms);
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "setpoint meta command")?;
        let mut r = Reader::new(packet.data(), "notify setpoints stop");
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
        let remain_valid_ms = r.u32()?;
        r.finish()?;
        Ok(NotifySetpointsStop { remain_valid_ms })
    }
}

impl Describe for NotifySetpointsStop {
    fn kind(&self) -> &'static str {
        "notify_setpoints_stop"
    }

    fn fields(&self) -> Vec<Field> {
        // The wire's remainValidMillisecs, shown in seconds.
        vec![Field::with_unit(
            "remain_valid",
            f64::from(self.remain_valid_ms) / 1000.0,
            "s",
        )]
    }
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

    fn check(sp: GenericSetpoint, expected: &str) {
        let bytes = sp.encode().to_vec();
        assert_eq!(bytes, hex(expected), "{sp:?}");
        let p = Packet::try_from(&bytes[..]).unwrap();
        assert_eq!(GenericSetpoint::decode(&p).unwrap().encode(), sp.encode());
    }

    #[test]
    fn vectors_9_2() {
        // #2
        check(GenericSetpoint::stop(), "7C 00");
        // #4, #5
        check(
            GenericSetpoint::velocity_world(0.5, -0.25, 0.1, 30.0, 12),
            "7C 08 00 00 00 3f 00 00 80 be cd cc cc 3d 00 00 f0 41",
        );
        check(
            GenericSetpoint::velocity_world(0.5, -0.25, 0.1, 30.0, 8),
            "7C 01 00 00 00 3f 00 00 80 be cd cc cc 3d 00 00 f0 c1",
        );
        // #6
        check(
            GenericSetpoint::z_distance(5.0, -5.0, 0.0, 0.4, 12),
            "7C 09 00 00 a0 40 00 00 a0 c0 00 00 00 00 cd cc cc 3e",
        );
        // #7, #8
        check(
            GenericSetpoint::hover(0.2, 0.0, 10.0, 0.5, 12),
            "7C 0a cd cc 4c 3e 00 00 00 00 00 00 20 41 00 00 00 3f",
        );
        check(
            GenericSetpoint::hover(0.2, 0.0, 10.0, 0.5, 8),
            "7C 05 cd cc 4c 3e 00 00 00 00 00 00 20 c1 00 00 00 3f",
        );
        // #9
        check(
            GenericSetpoint::position(1.0, 2.0, 0.5, 90.0),
            "7C 07 00 00 80 3f 00 00 00 40 00 00 00 3f 00 00 b4 42",
        );
        // #10
        let h = std::f32::consts::FRAC_1_SQRT_2;
        check(
            GenericSetpoint::full_state(FullState {
                position: [1.0, -0.5, 0.75],
                velocity: [0.1, 0.2, -0.3],
                acceleration: [0.0, 0.0, 1.5],
                orientation: [0.0, 0.0, h, h],
                angular_rate: [0.0, 0.0, 0.5],
            }),
            "7C 06 e8 03 0c fe ee 02 64 00 c8 00 d4 fe 00 00 00 00 dc 05 ff 01 00 80 00 00 00 00 f4 01",
        );
        // #11
        check(
            GenericSetpoint::manual(0.0, 0.0, 0.0, 50.0, false),
            "7C 0b 00 00 00 00 00 00 00 80 00 00 00 00 b8 88 00",
        );
        // #3
        let n = NotifySetpointsStop { remain_valid_ms: 0 };
        assert_eq!(n.encode().to_vec(), hex("7D 00 00 00 00 00"));
        assert_eq!(NotifySetpointsStop::decode(&n.encode()), Ok(n));
    }

    #[test]
    fn quantisation_matches_cflib_and_clamps() {
        assert_eq!(quantize_milli(0.7), 700);
        assert_eq!(quantize_milli(-0.3), -300);
        assert_eq!(quantize_milli(0.0019), 1);
        assert_eq!(quantize_milli(-0.0019), -1);
        assert_eq!(quantize_milli(40.0), i16::MAX);
        assert_eq!(quantize_milli(-40.0), i16::MIN);
        assert_eq!(quantize_milli(f32::NAN), 0);
        assert_eq!(quantize_milli(f32::INFINITY), i16::MAX);
    }

    #[test]
    fn lengths_and_types_are_checked() {
        // Position without length assert in firmware: we still demand the exact size.
        let mut d = hex("07 00 00 80 3f 00 00 00 40 00 00 00 3f 00 00 b4 42");
        let p = Packet::new(7, 0, &d).unwrap();
        assert!(GenericSetpoint::decode(&p).is_ok());
        d.push(0);
        // Type 7 accepts 17 bytes at the packet level? No: Packet refuses it, like all types.
        assert!(Packet::new(7, 0, &d).is_err());
        let wrong = Packet::new(7, 1, &[0, 0, 0, 0, 0]).unwrap();
        assert!(matches!(
            GenericSetpoint::decode(&wrong),
            Err(DecodeError::WrongPort { .. })
        ));
        let extra = Packet::new(7, 1, &[0, 0, 0, 0, 0, 9]).unwrap();
        assert!(matches!(
            NotifySetpointsStop::decode(&extra),
            Err(DecodeError::Length { .. })
        ));
        let other = Packet::new(7, 1, &[1, 0, 0, 0, 0]).unwrap();
        assert!(matches!(
            NotifySetpointsStop::decode(&other),
            Err(DecodeError::UnknownType { byte: 1, .. })
        ));
        // Manual rate flag other than 0/1.
        let mut m = GenericSetpoint::manual(1.0, 2.0, 3.0, 10.0, true)
            .encode()
            .to_vec();
        *m.last_mut().unwrap() = 2;
        let p = Packet::try_from(&m[..]).unwrap();
        assert!(matches!(
            GenericSetpoint::decode(&p),
            Err(DecodeError::Invalid { .. })
        ));
    }

    #[test]
    fn cppm_aux_bound() {
        assert_eq!(
            CppmChannels::new(1500, 1500, 1500, 1000, &[1000; 11]),
            Err(SetpointError::TooManyAux(11))
        );
        let c = CppmChannels::new(1500, 1400, 1600, 1000, &[2000, 1000]).unwrap();
        let p = GenericSetpoint::Cppm(c).encode();
        assert_eq!(
            p.to_vec(),
            hex("7C 03 02 dc 05 78 05 40 06 e8 03 d0 07 e8 03")
        );
        assert_eq!(GenericSetpoint::decode(&p), Ok(GenericSetpoint::Cppm(c)));
    }

    #[test]
    fn protocol_gates() {
        assert!(matches!(
            GenericSetpoint::hover(0.0, 0.0, 5.0, 1.0, 9),
            GenericSetpoint::Hover { yawrate: 5.0, .. }
        ));
        assert!(matches!(
            GenericSetpoint::z_distance(0.0, 0.0, 5.0, 1.0, 8),
            GenericSetpoint::ZDistanceLegacy { yawrate: -5.0, .. }
        ));
        assert!(matches!(
            GenericSetpoint::manual(0.0, 0.0, 0.0, 100.0, false),
            GenericSetpoint::Manual { thrust: 60000, .. }
        ));
        assert!(matches!(
            GenericSetpoint::manual(0.0, 0.0, 0.0, -5.0, false),
            GenericSetpoint::Manual { thrust: 10001, .. }
        ));
    }

    fn finite() -> impl Strategy<Value = f32> {
        prop_oneof![-1.0e6f32..1.0e6, any::<f32>()]
    }

    fn unit_quat() -> impl Strategy<Value = [f32; 4]> {
        prop::array::uniform4(-1.0f32..1.0).prop_filter_map("non-degenerate", |v| {
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            (n > 1e-3).then(|| [v[0] / n, v[1] / n, v[2] / n, v[3] / n])
        })
    }

    fn full_state() -> impl Strategy<Value = FullState> {
        let v3 = || prop::array::uniform3(-32.0f32..32.0);
        (v3(), v3(), v3(), unit_quat(), v3()).prop_map(|(p, v, a, q, w)| FullState {
            position: p,
            velocity: v,
            acceleration: a,
            orientation: q,
            angular_rate: w,
        })
    }

    fn setpoint() -> impl Strategy<Value = GenericSetpoint> {
        let f4 = || prop::array::uniform4(finite());
        prop_oneof![
            Just(GenericSetpoint::Stop),
            f4().prop_map(|[a, b, c, d]| GenericSetpoint::VelocityWorldLegacy {
                vx: a,
                vy: b,
                vz: c,
                yawrate: d
            }),
            f4().prop_map(|[a, b, c, d]| GenericSetpoint::ZDistanceLegacy {
                roll: a,
                pitch: b,
                yawrate: c,
                z: d
            }),
            (
                any::<[u16; 4]>(),
                prop::collection::vec(any::<u16>(), 0..=CPPM_MAX_AUX)
            )
                .prop_map(|(c, aux)| GenericSetpoint::Cppm(
                    CppmChannels::new(c[0], c[1], c[2], c[3], &aux).unwrap()
                )),
            f4().prop_map(|[a, b, c, d]| GenericSetpoint::AltHold {
                roll: a,
                pitch: b,
                yawrate: c,
                vz: d
            }),
            f4().prop_map(|[a, b, c, d]| GenericSetpoint::HoverLegacy {
                vx: a,
                vy: b,
                yawrate: c,
                z: d
            }),
            full_state().prop_map(GenericSetpoint::FullState),
            f4().prop_map(|[a, b, c, d]| GenericSetpoint::Position {
                x: a,
                y: b,
                z: c,
                yaw: d
            }),
            f4().prop_map(|[a, b, c, d]| GenericSetpoint::VelocityWorld {
                vx: a,
                vy: b,
                vz: c,
                yawrate: d
            }),
            f4().prop_map(|[a, b, c, d]| GenericSetpoint::ZDistance {
                roll: a,
                pitch: b,
                yawrate: c,
                z: d
            }),
            f4().prop_map(|[a, b, c, d]| GenericSetpoint::Hover {
                vx: a,
                vy: b,
                yawrate: c,
                z: d
            }),
            (f4(), any::<u16>(), any::<bool>()).prop_map(|([a, b, c, _], t, r)| {
                GenericSetpoint::Manual {
                    roll: a,
                    pitch: b,
                    yawrate: c,
                    thrust: t,
                    rate: r,
                }
            }),
        ]
    }

    fn bits_eq(a: &GenericSetpoint, b: &GenericSetpoint) -> bool {
        // Compare encodings: equal bytes means equal f32 bits, which also covers NaN payloads.
        a.encode() == b.encode() && a.type_byte() == b.type_byte()
    }

    proptest! {
        #[test]
        fn encode_never_fails_and_round_trips(sp in setpoint()) {
            let p = sp.encode();
            // Never the null fallback: always a real port-7 ch-0 packet of the exact length.
            prop_assert_eq!((p.port(), p.channel()), (7, 0));
            let d = GenericSetpoint::decode(&p).unwrap();
            match (sp, d) {
                (GenericSetpoint::FullState(a), GenericSetpoint::FullState(b)) => {
                    for (x, y) in a.position.iter().chain(&a.velocity).chain(&a.acceleration)
                        .chain(&a.angular_rate)
                        .zip(b.position.iter().chain(&b.velocity).chain(&b.acceleration)
                        .chain(&b.angular_rate))
                    {
                        prop_assert!((x - y).abs() <= 1.0e-3 + 1e-6, "{} vs {}", x, y);
                    }
                    let dot: f32 = a.orientation.iter().zip(&b.orientation).map(|(x, y)| x * y).sum();
                    prop_assert!(dot.abs() > 0.999);
                    // Decoded values re-encode to the same bytes, except the quaternion: the
                    // firmware's scheme sets sign bits on zero components of a flipped q,
                    // which decompress to -0.0 and recompress unsigned (same rotation).
                    let e = d.encode();
                    prop_assert_eq!(&e.data()[..19], &p.data()[..19]);
                    prop_assert_eq!(&e.data()[23..], &p.data()[23..]);
                }
                _ => prop_assert!(bits_eq(&sp, &d), "{:?} vs {:?}", sp, d),
            }
            prop_assert!(!d.kind().is_empty());
            let _ = d.fields();
        }

        #[test]
        fn decode_arbitrary_never_panics(bytes in crate::decode::strategies::raw_packet(&[(7, 0), (7, 1)])) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                if let Ok(sp) = GenericSetpoint::decode(&p) {
                    prop_assert_eq!(sp.type_byte(), p.data()[0]);
                    let _ = sp.fields();
                }
                if let Ok(n) = NotifySetpointsStop::decode(&p) {
                    prop_assert_eq!(n.encode(), p.with_link_bits(3));
                }
            }
        }

        #[test]
        fn decode_port7_payloads(ty in 0u8..13, rest in prop::collection::vec(any::<u8>(), 29)) {
            let len = crate::packet::generic_setpoint_data_len(ty, rest.first().copied());
            let mut data = vec![ty];
            data.extend(rest.iter().take(len.unwrap_or(3)));
            match Packet::new(7, 0, &data) {
                Ok(p) => match GenericSetpoint::decode(&p) {
                    // Every packet the firmware accepts decodes (manual rate flag aside), and
                    // re-encodes to the same bytes unless quantised or carrying reserved bits.
                    Ok(sp) => {
                        if ty != 3 && ty != 6 {
                            prop_assert_eq!(sp.encode(), p);
                        }
                        prop_assert_eq!(sp.encode().data_len(), p.data_len());
                    }
                    Err(e) => prop_assert!(ty == 11, "{:?}", e),
                },
                Err(_) => prop_assert!(len.is_none()),
            }
        }

        #[test]
        fn notify_round_trip(ms in any::<u32>()) {
            let n = NotifySetpointsStop { remain_valid_ms: ms };
            prop_assert_eq!(NotifySetpointsStop::decode(&n.encode()), Ok(n));
        }
    }
}
