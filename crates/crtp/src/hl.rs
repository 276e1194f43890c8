//! Port 8 channel 0: the high-level commander (onboard planner: takeoff, land, go-to,
//! trajectories) and its 4-byte reply.
//!
//! Source: crazyflie-firmware: src/modules/src/crtp_commander_high_level.c (packet structs,
//! `NUM_TRAJECTORY_DEFINITIONS`), src/modules/interface/crtp_commander_high_level.h; cflib:
//! crazyflie/high_level_commander.py (which command each protocol version gets).
//!
//! Angles are radians, lengths metres in the world frame (ENU, z up), times seconds, exactly the
//! `f32` on the wire. Flags are bytes on the wire; like the firmware, decoding treats any non-zero
//! byte as true.
//!
//! A Crazyflie obeys a command when `group_mask == 0` ([`ALL_GROUPS`]) or when it shares a bit
//! with its `hlCommander.groupmask` parameter.

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::packet::{Packet, port};
use crate::setpoint::writer_packet;
use crate::wire::{Reader, Writer};
use thiserror::Error;

/// Group mask addressing every Crazyflie.
pub const ALL_GROUPS: u8 = 0;

/// Trajectory slots the firmware keeps (`NUM_TRAJECTORY_DEFINITIONS`): ids `0..10`.
///
/// The protocol reference says "trajId < 31" (31 is how many poly4d pieces fit the 4 KiB
/// trajectory memory); the firmware's `define_trajectory` answers ENOEXEC from id 10 on.
pub const MAX_TRAJECTORIES: u8 = 10;

/// Reply errno: the supervisor does not allow flight (`EBUSY`).
pub const ERRNO_EBUSY: u8 = 16;
/// Reply errno: unknown command or invalid trajectory (`ENOEXEC`).
pub const ERRNO_ENOEXEC: u8 = 8;

/// Why a high-level command could not be built.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum HlError {
    /// A trajectory id the firmware has no slot for.
    #[error("trajectory id {0} out of range: the firmware keeps ids 0..10")]
    TrajectoryId(u8),
}

/// Where a trajectory is stored (`TRAJECTORY_LOCATION_*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TrajectoryLocation {
    /// 0: invalid / not defined.
    Invalid,
    /// 1: in the trajectory memory (memory type 0x12, uploaded over port 4).
    Mem,
    /// Any other byte, kept so decoding is lossless.
    Other(u8),
}

impl TrajectoryLocation {
    /// The wire byte.
    pub fn byte(self) -> u8 {
        match self {
            TrajectoryLocation::Invalid => 0,
            TrajectoryLocation::Mem => 1,
            TrajectoryLocation::Other(b) => b,
        }
    }

    /// From the wire byte.
    pub fn from_byte(b: u8) -> TrajectoryLocation {
        match b {
            0 => TrajectoryLocation::Invalid,
            1 => TrajectoryLocation::Mem,
            b => TrajectoryLocation::Other(b),
        }
    }
}

/// Trajectory encoding (`CRTP_CHL_TRAJECTORY_TYPE_*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TrajectoryType {
    /// 0: uncompressed 7th-order polynomials, 132 bytes per piece.
    Poly4d,
    /// 1: compressed polynomials.
    Poly4dCompressed,
    /// Any other byte, kept so decoding is lossless.
    Other(u8),
}

impl TrajectoryType {
    /// The wire byte.
    pub fn byte(self) -> u8 {
        match self {
            TrajectoryType::Poly4d => 0,
            TrajectoryType::Poly4dCompressed => 1,
            TrajectoryType::Other(b) => b,
        }
    }

    /// From the wire byte.
    pub fn from_byte(b: u8) -> TrajectoryType {
        match b {
            0 => TrajectoryType::Poly4d,
            1 => TrajectoryType::Poly4dCompressed,
            b => TrajectoryType::Other(b),
        }
    }
}

/// A high-level commander command; the variant name is the firmware command (byte in the doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HlCommand {
    /// 0 SET_GROUP_MASK (deprecated in favour of the `hlCommander.groupmask` param, still
    /// decoded, and still sent by cflib).
    SetGroupMask {
        /// groups this Crazyflie belongs to, bit mask
        group_mask: u8,
    },
    /// 1 TAKEOFF (deprecated; keeps the current yaw).
    Takeoff {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// target height, m, world frame (absolute)
        height: f32,
        /// duration, s
        duration: f32,
    },
    /// 2 LAND (deprecated; keeps the current yaw).
    Land {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// target height, m, world frame (absolute)
        height: f32,
        /// duration, s
        duration: f32,
    },
    /// 3 STOP: the planner stops and the motors cut.
    Stop {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
    },
    /// 4 GO_TO (protocol < 8; always a smooth polynomial).
    GoTo {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// true: target relative to the current setpoint
        relative: bool,
        /// target x, m, world frame
        x: f32,
        /// target y, m, world frame
        y: f32,
        /// target z, m, world frame
        z: f32,
        /// target yaw, rad
        yaw: f32,
        /// duration, s
        duration: f32,
    },
    /// 5 START_TRAJECTORY (protocol < 10).
    StartTrajectory {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// true: trajectory shifted to start at the current position
        relative: bool,
        /// true: fly it backwards
        reversed: bool,
        /// trajectory slot
        trajectory_id: u8,
        /// time scale factor, 1 = as defined, 2 = twice as slow
        timescale: f32,
    },
    /// 6 DEFINE_TRAJECTORY: bind a slot to a region of trajectory memory.
    DefineTrajectory {
        /// trajectory slot (the firmware accepts `0..MAX_TRAJECTORIES`)
        trajectory_id: u8,
        /// storage
        location: TrajectoryLocation,
        /// encoding
        trajectory_type: TrajectoryType,
        /// byte offset into trajectory memory
        offset: u32,
        /// number of polynomial pieces
        n_pieces: u8,
    },
    /// 7 TAKEOFF_2.
    Takeoff2 {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// target height, m, world frame (absolute)
        height: f32,
        /// target yaw, rad (ignored when `use_current_yaw`)
        yaw: f32,
        /// true: keep the current yaw
        use_current_yaw: bool,
        /// duration, s
        duration: f32,
    },
    /// 8 LAND_2.
    Land2 {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// target height, m, world frame (absolute)
        height: f32,
        /// target yaw, rad (ignored when `use_current_yaw`)
        yaw: f32,
        /// true: keep the current yaw
        use_current_yaw: bool,
        /// duration, s
        duration: f32,
    },
    /// 9 TAKEOFF_WITH_VELOCITY (firmware only; cflib 0.1.34 has no API).
    TakeoffWithVelocity {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// target height, m (absolute, or above the current height if `height_is_relative`)
        height: f32,
        /// true: `height` is relative to the current height
        height_is_relative: bool,
        /// target yaw, rad (ignored when `use_current_yaw`)
        yaw: f32,
        /// true: keep the current yaw
        use_current_yaw: bool,
        /// climb rate, m/s; ≤ 0 selects the `hlCommander.vtoff` parameter
        velocity: f32,
    },
    /// 10 LAND_WITH_VELOCITY (firmware only).
    LandWithVelocity {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// target height, m (absolute, or relative if `height_is_relative`)
        height: f32,
        /// true: `height` is relative to the current height
        height_is_relative: bool,
        /// target yaw, rad (ignored when `use_current_yaw`)
        yaw: f32,
        /// true: keep the current yaw
        use_current_yaw: bool,
        /// descent rate, m/s; ≤ 0 selects the `hlCommander.vland` parameter
        velocity: f32,
    },
    /// 11 SPIRAL (protocol ≥ 8), relative to the current setpoint.
    Spiral {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// true: fly the spiral sideways instead of nose-forward
        sideways: bool,
        /// true: clockwise instead of counter-clockwise
        clockwise: bool,
        /// swept angle, rad
        phi: f32,
        /// initial radius, m
        r0: f32,
        /// final radius, m
        rf: f32,
        /// height change, m
        dz: f32,
        /// duration, s
        duration: f32,
    },
    /// 12 GO_TO_2 (protocol ≥ 8).
    GoTo2 {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// true: target relative to the current setpoint
        relative: bool,
        /// true: straight-line (linear) interpolation instead of a smooth polynomial
        linear: bool,
        /// target x, m, world frame
        x: f32,
        /// target y, m, world frame
        y: f32,
        /// target z, m, world frame
        z: f32,
        /// target yaw, rad
        yaw: f32,
        /// duration, s
        duration: f32,
    },
    /// 13 START_TRAJECTORY_2 (protocol ≥ 10).
    StartTrajectory2 {
        /// addressed groups, bit mask (0 = all)
        group_mask: u8,
        /// true: trajectory shifted to start at the current position
        relative_position: bool,
        /// true: trajectory yaw relative to the current yaw
        relative_yaw: bool,
        /// true: fly it backwards
        reversed: bool,
        /// trajectory slot
        trajectory_id: u8,
        /// time scale factor, 1 = as defined
        timescale: f32,
    },
}

impl HlCommand {
    /// The command byte.
    pub fn command_byte(&self) -> u8 {
        match self {
            HlCommand::SetGroupMask { .. } => 0,
            HlCommand::Takeoff { .. } => 1,
            HlCommand::Land { .. } => 2,
            HlCommand::Stop { .. } => 3,
            HlCommand::GoTo { .. } => 4,
            HlCommand::StartTrajectory { .. } => 5,
            HlCommand::DefineTrajectory { .. } => 6,
            HlCommand::Takeoff2 { .. } => 7,
            HlCommand::Land2 { .. } => 8,
            HlCommand::TakeoffWithVelocity { .. } => 9,
            HlCommand::LandWithVelocity { .. } => 10,
            HlCommand::Spiral { .. } => 11,
            HlCommand::GoTo2 { .. } => 12,
            HlCommand::StartTrajectory2 { .. } => 13,
        }
    }

    /// cflib `set_group_mask`.
    pub fn set_group_mask(group_mask: u8) -> HlCommand {
        HlCommand::SetGroupMask { group_mask }
    }

    /// cflib `takeoff`: TAKEOFF_2 to absolute `height` (m) over `duration` (s). `yaw` in rad, or
    /// `None` to keep the current yaw. (cflib's default is `yaw=0.0`, which turns to 0.)
    pub fn takeoff(height: f32, duration: f32, group_mask: u8, yaw: Option<f32>) -> HlCommand {
        HlCommand::Takeoff2 {
            group_mask,
            height,
            yaw: yaw.unwrap_or(0.0),
            use_current_yaw: yaw.is_none(),
            duration,
        }
    }

    /// cflib `land`: LAND_2, arguments as [`HlCommand::takeoff`].
    pub fn land(height: f32, duration: f32, group_mask: u8, yaw: Option<f32>) -> HlCommand {
        HlCommand::Land2 {
            group_mask,
            height,
            yaw: yaw.unwrap_or(0.0),
            use_current_yaw: yaw.is_none(),
            duration,
        }
    }

    /// cflib `stop`.
    pub fn stop(group_mask: u8) -> HlCommand {
        HlCommand::Stop { group_mask }
    }

    /// cflib `go_to`: GO_TO_2 for protocol ≥ 8, else GO_TO (which has no `linear`: the flag
    /// is dropped, as cflib does). Target m world frame, yaw rad, duration s.
    pub fn go_to(
        target: [f32; 3],
        yaw: f32,
        duration: f32,
        relative: bool,
        linear: bool,
        group_mask: u8,
        protocol_version: u8,
    ) -> HlCommand {
        let [x, y, z] = target;
        if protocol_version >= 8 {
            HlCommand::GoTo2 {
                group_mask,
                relative,
                linear,
                x,
                y,
                z,
                yaw,
                duration,
            }
        } else {
            HlCommand::GoTo {
                group_mask,
                relative,
                x,
                y,
                z,
                yaw,
                duration,
            }
        }
    }

    /// cflib `start_trajectory`: START_TRAJECTORY_2 for protocol ≥ 10, else START_TRAJECTORY
    /// (which has no relative yaw: dropped, as cflib does).
    pub fn start_trajectory(
        trajectory_id: u8,
        timescale: f32,
        relative_position: bool,
        relative_yaw: bool,
        reversed: bool,
        group_mask: u8,
        protocol_version: u8,
    ) -> HlCommand {
        if protocol_version >= 10 {
            HlCommand::StartTrajectory2 {
                group_mask,
                relative_position,
                relative_yaw,
                reversed,
                trajectory_id,
                timescale,
            }
        } else {
            HlCommand::StartTrajectory {
                group_mask,
                relative: relative_position,
                reversed,
                trajectory_id,
                timescale,
            }
        }
    }

    /// cflib `define_trajectory`: a trajectory in memory at byte `offset` with `n_pieces`
    /// pieces. Refuses ids the firmware has no slot for.
    pub fn define_trajectory(
        trajectory_id: u8,
        offset: u32,
        n_pieces: u8,
        trajectory_type: TrajectoryType,
    ) -> Result<HlCommand, HlError> {
        if trajectory_id >= MAX_TRAJECTORIES {
            return Err(HlError::TrajectoryId(trajectory_id));
        }
        Ok(HlCommand::DefineTrajectory {
            trajectory_id,
            location: TrajectoryLocation::Mem,
            trajectory_type,
            offset,
            n_pieces,
        })
    }

    /// cflib `spiral` (protocol ≥ 8; there is no fallback for older firmware). Like cflib,
    /// saturates `phi` to ±2π rad and negative radii to 0 m; the firmware's planner applies
    /// the same limits on receipt (crazyflie-firmware: src/modules/src/planner.c
    /// `plan_spiral_from`), so this changes the bytes, not the flight. NaN passes unchanged.
    #[allow(clippy::too_many_arguments)]
    pub fn spiral(
        phi: f32,
        r0: f32,
        rf: f32,
        dz: f32,
        duration: f32,
        sideways: bool,
        clockwise: bool,
        group_mask: u8,
    ) -> HlCommand {
        use std::f32::consts::TAU;
        // `clamp` keeps NaN and -0.0, as cflib's comparisons do; `max` would not for the radii.
        let phi = phi.clamp(-TAU, TAU);
        let r0 = if r0 < 0.0 { 0.0 } else { r0 };
        let rf = if rf < 0.0 { 0.0 } else { rf };
        HlCommand::Spiral {
            group_mask,
            sideways,
            clockwise,
            phi,
            r0,
            rf,
            dz,
            duration,
        }
    }
}

fn flag(r: &mut Reader<'_>) -> Result<bool, DecodeError> {
    Ok(r.u8()? != 0)
}

impl Command for HlCommand {
    const PORT: u8 = port::SETPOINT_HL;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.command_byte());
        match *self {
            HlCommand::SetGroupMask { group_mask } | HlCommand::Stop { group_mask } => {
                w.u8(group_mask);
            }
            HlCommand::Takeoff {
                group_mask,
                height,
                duration,
            }
            | HlCommand::Land {
                group_mask,
                height,
                duration,
            } => {
                w.u8(group_mask).f32(height).f32(duration);
            }
            HlCommand::GoTo {
                group_mask,
                relative,
                x,
                y,
                z,
                yaw,
                duration,
            } => {
                w.u8(group_mask).u8(u8::from(relative));
                w.f32(x).f32(y).f32(z).f32(yaw).f32(duration);
            }
            HlCommand::StartTrajectory {
                group_mask,
                relative,
                reversed,
                trajectory_id,
                timescale,
            } => {
                w.u8(group_mask)
                    .u8(u8::from(relative))
                    .u8(u8::from(reversed))
                    .u8(trajectory_id)
                    .f32(timescale);
            }
            HlCommand::DefineTrajectory {
                trajectory_id,
                location,
                trajectory_type,
                offset,
                n_pieces,
            } => {
                w.u8(trajectory_id)
                    .u8(location.byte())
                    .u8(trajectory_type.byte())
                    .u32(offset)
                    .u8(n_pieces);
            }
            HlCommand::Takeoff2 {
                group_mask,
                height,
                yaw,
                use_current_yaw,
                duration,
            }
            | HlCommand::Land2 {
                group_mask,
                height,
                yaw,
                use_current_yaw,
                duration,
            } => {
                w.u8(group_mask)
                    .f32(height)
                    .f32(yaw)
                    .u8(u8::from(use_current_yaw))
                    .f32(duration);
            }
            HlCommand::TakeoffWithVelocity {
                group_mask,
                height,
                height_is_relative,
                yaw,
                use_current_yaw,
                velocity,
            }
            | HlCommand::LandWithVelocity {
                group_mask,
                height,
                height_is_relative,
                yaw,
                use_current_yaw,
                velocity,
            } => {
                w.u8(group_mask)
                    .f32(height)
                    .u8(u8::from(height_is_relative))
                    .f32(yaw)
                    .u8(u8::from(use_current_yaw))
                    .f32(velocity);
            }
            HlCommand::Spiral {
                group_mask,
                sideways,
                clockwise,
                phi,
                r0,
                rf,
                dz,
                duration,
            } => {
                w.u8(group_mask)
                    .u8(u8::from(sideways))
                    .u8(u8::from(clockwise));
                w.f32(phi).f32(r0).f32(rf).f32(dz).f32(duration);
            }
            HlCommand::GoTo2 {
                group_mask,
                relative,
                linear,
                x,
                y,
                z,
                yaw,
                duration,
            } => {
                w.u8(group_mask).u8(u8::from(relative)).u8(u8::from(linear));
                w.f32(x).f32(y).f32(z).f32(yaw).f32(duration);
            }
            HlCommand::StartTrajectory2 {
                group_mask,
                relative_position,
                relative_yaw,
                reversed,
                trajectory_id,
                timescale,
            } => {
                w.u8(group_mask)
                    .u8(u8::from(relative_position))
                    .u8(u8::from(relative_yaw))
                    .u8(u8::from(reversed))
                    .u8(trajectory_id)
                    .f32(timescale);
            }
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "high-level commander packet")?;
        let mut r = Reader::new(packet.data(), "high-level command");
        let r = &mut r;
        let cmd = match r.u8()? {
            0 => HlCommand::SetGroupMask {
                group_mask: r.u8()?,
            },
            b @ (1 | 2) => {
                let (group_mask, height, duration) = (r.u8()?, r.f32()?, r.f32()?);
                if b == 1 {
                    HlCommand::Takeoff {
                        group_mask,
                        height,
                        duration,
                    }
                } else {
                    HlCommand::Land {
                        group_mask,
                        height,
                        duration,
                    }
                }
            }
            3 => HlCommand::Stop {
                group_mask: r.u8()?,
            },
            4 => HlCommand::GoTo {
                group_mask: r.u8()?,
                relative: flag(r)?,
                x: r.f32()?,
                y: r.f32()?,
                z: r.f32()?,
                yaw: r.f32()?,
                duration: r.f32()?,
            },
            5 => HlCommand::StartTrajectory {
                group_mask: r.u8()?,
                relative: flag(r)?,
                reversed: flag(r)?,
                trajectory_id: r.u8()?,
                timescale: r.f32()?,
            },
            6 => HlCommand::DefineTrajectory {
                trajectory_id: r.u8()?,
                location: TrajectoryLocation::from_byte(r.u8()?),
                trajectory_type: TrajectoryType::from_byte(r.u8()?),
                offset: r.u32()?,
                n_pieces: r.u8()?,
            },
            b @ (7 | 8) => {
                let group_mask = r.u8()?;
                let height = r.f32()?;
                let yaw = r.f32()?;
                let use_current_yaw = flag(r)?;
                let duration = r.f32()?;
                if b == 7 {
                    HlCommand::Takeoff2 {
                        group_mask,
                        height,
                        yaw,
                        use_current_yaw,
                        duration,
                    }
                } else {
                    HlCommand::Land2 {
                        group_mask,
                        height,
                        yaw,
                        use_current_yaw,
                        duration,
                    }
                }
            }
            b @ (9 | 10) => {
                let group_mask = r.u8()?;
                let height = r.f32()?;
                let height_is_relative = flag(r)?;
                let yaw = r.f32()?;
                let use_current_yaw = flag(r)?;
                let velocity = r.f32()?;
                if b == 9 {
                    HlCommand::TakeoffWithVelocity {
                        group_mask,
                        height,
                        height_is_relative,
                        yaw,
                        use_current_yaw,
                        velocity,
                    }
                } else {
                    HlCommand::LandWithVelocity {
                        group_mask,
                        height,
                        height_is_relative,
                        yaw,
                        use_current_yaw,
                        velocity,
                    }
                }
            }
            11 => HlCommand::Spiral {
                group_mask: r.u8()?,
                sideways: flag(r)?,
                clockwise: flag(r)?,
                phi: r.f32()?,
                r0: r.f32()?,
                rf: r.f32()?,
                dz: r.f32()?,
                duration: r.f32()?,
            },
            12 => HlCommand::GoTo2 {
                group_mask: r.u8()?,
                relative: flag(r)?,
                linear: flag(r)?,
                x: r.f32()?,
                y: r.f32()?,
                z: r.f32()?,
                yaw: r.f32()?,
                duration: r.f32()?,
            },
            13 => HlCommand::StartTrajectory2 {
                group_mask: r.u8()?,
                relative_position: flag(r)?,
                relative_yaw: flag(r)?,
                reversed: flag(r)?,
                trajectory_id: r.u8()?,
                timescale: r.f32()?,
            },
            byte => {
                return Err(DecodeError::UnknownType {
                    port: Self::PORT,
                    channel: Self::CHANNEL,
                    byte,
                });
            }
        };
        r.finish()?;
        Ok(cmd)
    }
}

fn fl(name: &'static str, v: f32, unit: &'static str) -> Field {
    Field::with_unit(name, f64::from(v), unit)
}

fn int(name: &'static str, v: impl Into<i64>) -> Field {
    Field::new(name, Value::Int(v.into()))
}

fn bool_field(name: &'static str, v: bool) -> Field {
    Field::new(name, Value::Bool(v))
}

impl Describe for HlCommand {
    fn kind(&self) -> &'static str {
        match self {
            HlCommand::SetGroupMask { .. } => "hl_set_group_mask",
            HlCommand::Takeoff { .. } => "hl_takeoff",
            HlCommand::Land { .. } => "hl_land",
            HlCommand::Stop { .. } => "hl_stop",
            HlCommand::GoTo { .. } => "hl_go_to",
            HlCommand::StartTrajectory { .. } => "hl_start_trajectory",
            HlCommand::DefineTrajectory { .. } => "hl_define_trajectory",
            HlCommand::Takeoff2 { .. } => "hl_takeoff_2",
            HlCommand::Land2 { .. } => "hl_land_2",
            HlCommand::TakeoffWithVelocity { .. } => "hl_takeoff_with_velocity",
            HlCommand::LandWithVelocity { .. } => "hl_land_with_velocity",
            HlCommand::Spiral { .. } => "hl_spiral",
            HlCommand::GoTo2 { .. } => "hl_go_to_2",
            HlCommand::StartTrajectory2 { .. } => "hl_start_trajectory_2",
        }
    }

    fn fields(&self) -> Vec<Field> {
        match *self {
            HlCommand::SetGroupMask { group_mask } | HlCommand::Stop { group_mask } => {
                vec![int("group_mask", group_mask)]
            }
            HlCommand::Takeoff {
                group_mask,
                height,
                duration,
            }
            | HlCommand::Land {
                group_mask,
                height,
                duration,
            } => vec![
                int("group_mask", group_mask),
                fl("height", height, "m"),
                fl("duration", duration, "s"),
            ],
            HlCommand::GoTo {
                group_mask,
                relative,
                x,
                y,
                z,
                yaw,
                duration,
            } => vec![
                int("group_mask", group_mask),
                bool_field("relative", relative),
                fl("x", x, "m"),
                fl("y", y, "m"),
                fl("z", z, "m"),
                fl("yaw", yaw, "rad"),
                fl("duration", duration, "s"),
            ],
            HlCommand::StartTrajectory {
                group_mask,
                relative,
                reversed,
                trajectory_id,
                timescale,
            } => vec![
                int("group_mask", group_mask),
                bool_field("relative", relative),
                bool_field("reversed", reversed),
                int("trajectory_id", trajectory_id),
                Field::new("timescale", Value::Float(f64::from(timescale))),
            ],
            HlCommand::DefineTrajectory {
                trajectory_id,
                location,
                trajectory_type,
                offset,
                n_pieces,
            } => vec![
                int("trajectory_id", trajectory_id),
                int("location", location.byte()),
                int("type", trajectory_type.byte()),
                int("offset", offset),
                int("n_pieces", n_pieces),
            ],
            HlCommand::Takeoff2 {
                group_mask,
                height,
                yaw,
                use_current_yaw,
                duration,
            }
            | HlCommand::Land2 {
                group_mask,
                height,
                yaw,
                use_current_yaw,
                duration,
            } => vec![
                int("group_mask", group_mask),
                fl("height", height, "m"),
                fl("yaw", yaw, "rad"),
                bool_field("use_current_yaw", use_current_yaw),
                fl("duration", duration, "s"),
            ],
            HlCommand::TakeoffWithVelocity {
                group_mask,
                height,
                height_is_relative,
                yaw,
                use_current_yaw,
                velocity,
            }
            | HlCommand::LandWithVelocity {
                group_mask,
                height,
                height_is_relative,
                yaw,
                use_current_yaw,
                velocity,
            } => vec![
                int("group_mask", group_mask),
                fl("height", height, "m"),
                bool_field("height_is_relative", height_is_relative),
                fl("yaw", yaw, "rad"),
                bool_field("use_current_yaw", use_current_yaw),
                fl("velocity", velocity, "m/s"),
            ],
            HlCommand::Spiral {
                group_mask,
                sideways,
                clockwise,
                phi,
                r0,
                rf,
                dz,
                duration,
            } => vec![
                int("group_mask", group_mask),
                bool_field("sideways", sideways),
                bool_field("clockwise", clockwise),
                fl("phi", phi, "rad"),
                fl("r0", r0, "m"),
                fl("rf", rf, "m"),
                fl("dz", dz, "m"),
                fl("duration", duration, "s"),
            ],
            HlCommand::GoTo2 {
                group_mask,
                relative,
                linear,
                x,
                y,
                z,
                yaw,
                duration,
            } => vec![
                int("group_mask", group_mask),
                bool_field("relative", relative),
                bool_field("linear", linear),
                fl("x", x, "m"),
                fl("y", y, "m"),
                fl("z", z, "m"),
                fl("yaw", yaw, "rad"),
                fl("duration", duration, "s"),
            ],
            HlCommand::StartTrajectory2 {
                group_mask,
                relative_position,
                relative_yaw,
                reversed,
                trajectory_id,
                timescale,
            } => vec![
                int("group_mask", group_mask),
                bool_field("relative_position", relative_position),
                bool_field("relative_yaw", relative_yaw),
                bool_field("reversed", reversed),
                int("trajectory_id", trajectory_id),
                Field::new("timescale", Value::Float(f64::from(timescale))),
            ],
        }
    }
}

/// The high-level commander's answer on port 8 channel 0: the first three request bytes
/// echoed, then an errno (0 ok, [`ERRNO_EBUSY`], [`ERRNO_ENOEXEC`]).
///
/// No request is 4 bytes long, so the length alone tells a reply from a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HlReply {
    /// first three data bytes of the request (command byte first)
    pub echoed: [u8; 3],
    /// 0 on success, else an errno
    pub errno: u8,
}

impl HlReply {
    /// The command byte being answered.
    pub fn command_byte(&self) -> u8 {
        self.echoed[0]
    }

    /// True when the firmware accepted the command.
    pub fn is_ok(&self) -> bool {
        self.errno == 0
    }

    /// The reply the firmware sends for `request` with result `errno` (for the simulator);
    /// bytes past the request's end read as 0.
    pub fn for_request(request: &Packet, errno: u8) -> HlReply {
        let d = request.data();
        let b = |i: usize| d.get(i).copied().unwrap_or(0);
        HlReply {
            echoed: [b(0), b(1), b(2)],
            errno,
        }
    }
}

impl Command for HlReply {
    const PORT: u8 = port::SETPOINT_HL;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.bytes(&self.echoed).u8(self.errno);
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "high-level commander reply")?;
        let mut r = Reader::new(packet.data(), "high-level commander reply");
        let echoed = r.array::<3>()?;
        let errno = r.u8()?;
        r.finish()?;
        Ok(HlReply { echoed, errno })
    }
}

impl Describe for HlReply {
    fn kind(&self) -> &'static str {
        "hl_reply"
    }

    fn fields(&self) -> Vec<Field> {
        vec![
            int("command", self.echoed[0]),
            Field::new("echoed", Value::Bytes(self.echoed.to_vec())),
            int("errno", self.errno),
        ]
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

    fn check(c: HlCommand, expected: &str) {
        let p = c.encode();
        assert_eq!(p.to_vec(), hex(expected), "{c:?}");
        assert_eq!(HlCommand::decode(&p), Ok(c));
    }

    /// cflib 0.1.34 `spiral(10.0, -2.0, 3.0, 4.0, 5.0)` at protocol 12 (recorded with
    /// tests/oracle/cflib_oracle.py): phi saturated to 2π, r0 raised to 0.
    #[test]
    fn spiral_saturates_like_cflib() {
        check(
            HlCommand::spiral(10.0, -2.0, 3.0, 4.0, 5.0, false, false, ALL_GROUPS),
            "8C 0b 00 00 00 db 0f c9 40 00 00 00 00 00 00 40 40 00 00 80 40 00 00 a0 40",
        );
        let HlCommand::Spiral { phi, r0, rf, .. } =
            HlCommand::spiral(-7.0, -0.0, -1e-30, 0.0, 1.0, true, true, 1)
        else {
            panic!("not a spiral");
        };
        assert_eq!(phi, -std::f32::consts::TAU);
        // -0.0 is not below zero for cflib either: kept, sign bit and all.
        assert_eq!(r0.to_bits(), (-0.0f32).to_bits());
        assert_eq!(rf.to_bits(), 0);
    }

    #[test]
    // cflib's vector #18 passes the literal 1.5708, not pi/2.
    #[allow(clippy::approx_constant)]
    fn vectors_9_2() {
        check(HlCommand::set_group_mask(3), "8C 00 03"); // #12
        check(
            HlCommand::takeoff(0.5, 2.0, ALL_GROUPS, Some(0.0)),
            "8C 07 00 00 00 00 3f 00 00 00 00 00 00 00 00 40",
        ); // #13
        check(
            HlCommand::takeoff(0.5, 2.0, ALL_GROUPS, None),
            "8C 07 00 00 00 00 3f 00 00 00 00 01 00 00 00 40",
        ); // #14
        check(HlCommand::stop(ALL_GROUPS), "8C 03 00"); // #15
        check(
            HlCommand::go_to([1.0, -1.0, 0.5], 0.0, 3.0, false, false, 0, 12),
            "8C 0c 00 00 00 00 00 80 3f 00 00 80 bf 00 00 00 3f 00 00 00 00 00 00 40 40",
        ); // #16
        check(
            HlCommand::go_to([1.0, -1.0, 0.5], 0.0, 3.0, false, false, 0, 7),
            "8C 04 00 00 00 00 80 3f 00 00 80 bf 00 00 00 3f 00 00 00 00 00 00 40 40",
        ); // #17
        check(
            HlCommand::go_to([0.0, 0.0, 0.2], 1.5708, 2.0, true, true, 1, 12),
            "8C 0c 01 01 01 00 00 00 00 00 00 00 00 cd cc 4c 3e f9 0f c9 3f 00 00 00 40",
        ); // #18
        check(
            HlCommand::define_trajectory(1, 0, 10, TrajectoryType::Poly4d).unwrap(),
            "8C 06 01 01 00 00 00 00 00 0a",
        ); // #19
        check(
            HlCommand::start_trajectory(1, 1.0, true, false, false, 0, 12),
            "8C 0d 00 01 00 00 01 00 00 80 3f",
        ); // #20
        check(
            HlCommand::start_trajectory(1, 1.0, true, false, false, 0, 9),
            "8C 05 00 01 00 01 00 00 80 3f",
        ); // #21
    }

    #[test]
    fn layout_sizes_match_the_reference() {
        // Total sizes including the command byte, §4.5.
        let sizes = [
            (HlCommand::land(0.0, 1.0, 0, None), 15),
            (
                HlCommand::Takeoff {
                    group_mask: 0,
                    height: 1.0,
                    duration: 1.0,
                },
                10,
            ),
            (
                HlCommand::spiral(1.0, 1.0, 1.0, 0.0, 2.0, false, true, 0),
                24,
            ),
            (
                HlCommand::TakeoffWithVelocity {
                    group_mask: 0,
                    height: 1.0,
                    height_is_relative: true,
                    yaw: 0.0,
                    use_current_yaw: true,
                    velocity: 0.5,
                },
                16,
            ),
        ];
        for (c, n) in sizes {
            assert_eq!(c.encode().data_len(), n, "{c:?}");
        }
    }

    #[test]
    fn trajectory_id_is_checked() {
        assert_eq!(
            HlCommand::define_trajectory(10, 0, 1, TrajectoryType::Poly4d),
            Err(HlError::TrajectoryId(10))
        );
        assert!(HlCommand::define_trajectory(9, 0, 1, TrajectoryType::Poly4dCompressed).is_ok());
    }

    #[test]
    fn reply() {
        let req = HlCommand::takeoff(0.5, 2.0, 0, None).encode();
        let r = HlReply::for_request(&req, ERRNO_EBUSY);
        assert_eq!(r.encode().to_vec(), hex("8C 07 00 00 10"));
        assert_eq!(HlReply::decode(&r.encode()), Ok(r));
        assert!(!r.is_ok());
        assert_eq!(r.command_byte(), 7);
        // Short request: missing bytes read as zero.
        let r = HlReply::for_request(&HlCommand::stop(2).encode(), 0);
        assert_eq!(r.echoed, [3, 2, 0]);
        // A reply is not a command and vice versa.
        assert!(HlCommand::decode(&r.encode()).is_err());
        assert!(matches!(
            HlReply::decode(&req),
            Err(DecodeError::Length { .. })
        ));
        let extra = Packet::new(8, 0, &[3, 0, 0]).unwrap();
        assert!(matches!(
            HlCommand::decode(&extra),
            Err(DecodeError::Length { .. })
        ));
        let unknown = Packet::new(8, 0, &[14, 0]).unwrap();
        assert!(matches!(
            HlCommand::decode(&unknown),
            Err(DecodeError::UnknownType { byte: 14, .. })
        ));
    }

    fn f() -> impl Strategy<Value = f32> {
        any::<f32>().prop_filter("not NaN", |v| !v.is_nan())
    }

    fn cmd() -> impl Strategy<Value = HlCommand> {
        let b = any::<bool>;
        let u = any::<u8>;
        prop_oneof![
            u().prop_map(|group_mask| HlCommand::SetGroupMask { group_mask }),
            (u(), f(), f(), b()).prop_map(|(group_mask, height, duration, t)| if t {
                HlCommand::Takeoff {
                    group_mask,
                    height,
                    duration,
                }
            } else {
                HlCommand::Land {
                    group_mask,
                    height,
                    duration,
                }
            }),
            u().prop_map(|group_mask| HlCommand::Stop { group_mask }),
            (u(), b(), b(), prop::array::uniform5(f()), u()).prop_map(
                |(gm, rel, lin, [x, y, z, yaw, d], pv)| HlCommand::go_to(
                    [x, y, z],
                    yaw,
                    d,
                    rel,
                    lin,
                    gm,
                    pv
                )
            ),
            (u(), b(), b(), b(), u(), f(), u()).prop_map(|(gm, rp, ry, rev, id, ts, pv)| {
                HlCommand::start_trajectory(id, ts, rp, ry, rev, gm, pv)
            }),
            (u(), u(), u(), any::<u32>(), u()).prop_map(|(id, l, t, offset, n_pieces)| {
                HlCommand::DefineTrajectory {
                    trajectory_id: id,
                    location: TrajectoryLocation::from_byte(l),
                    trajectory_type: TrajectoryType::from_byte(t),
                    offset,
                    n_pieces,
                }
            }),
            (u(), f(), f(), f(), b(), b()).prop_map(|(gm, h, d, yaw, cur, t)| {
                let yaw = (!cur).then_some(yaw);
                if t {
                    HlCommand::takeoff(h, d, gm, yaw)
                } else {
                    HlCommand::land(h, d, gm, yaw)
                }
            }),
            (u(), f(), b(), f(), b(), f(), b()).prop_map(
                |(group_mask, height, height_is_relative, yaw, use_current_yaw, velocity, t)| {
                    if t {
                        HlCommand::TakeoffWithVelocity {
                            group_mask,
                            height,
                            height_is_relative,
                            yaw,
                            use_current_yaw,
                            velocity,
                        }
                    } else {
                        HlCommand::LandWithVelocity {
                            group_mask,
                            height,
                            height_is_relative,
                            yaw,
                            use_current_yaw,
                            velocity,
                        }
                    }
                }
            ),
            (u(), b(), b(), prop::array::uniform5(f())).prop_map(
                |(gm, s, c, [phi, r0, rf, dz, d])| HlCommand::spiral(phi, r0, rf, dz, d, s, c, gm)
            ),
        ]
    }

    /// Total size (command byte included) of commands 0..=13, from §4.5.
    const SIZES: [usize; 14] = [2, 10, 10, 2, 23, 9, 9, 15, 15, 16, 16, 24, 24, 10];

    proptest! {
        #[test]
        fn every_command_decodes_at_its_reference_size(cmd in 0u8..14, body in prop::collection::vec(any::<u8>(), 23)) {
            let n = SIZES[cmd as usize];
            let mut data = vec![cmd];
            data.extend_from_slice(&body[..n - 1]);
            let p = Packet::new(8, 0, &data).unwrap();
            let c = HlCommand::decode(&p).unwrap();
            prop_assert_eq!(c.command_byte(), cmd);
            prop_assert_eq!(c.encode().data_len(), n);
            // One byte more or less is refused.
            let long = Packet::new(8, 0, &[&data[..], &[0]].concat()).unwrap();
            prop_assert!(matches!(HlCommand::decode(&long), Err(DecodeError::Length { .. })), "long");
            let short = Packet::new(8, 0, &data[..n - 1]).unwrap();
            prop_assert!(matches!(HlCommand::decode(&short), Err(DecodeError::Truncated { .. })), "short");
        }

        #[test]
        fn round_trip(c in cmd()) {
            let p = c.encode();
            prop_assert_eq!((p.port(), p.channel()), (8, 0));
            prop_assert_eq!(HlCommand::decode(&p), Ok(c));
            prop_assert!(c.kind().starts_with("hl_") && !c.fields().is_empty());
        }

        #[test]
        fn reply_round_trip(e in any::<[u8; 3]>(), errno in any::<u8>()) {
            let r = HlReply { echoed: e, errno };
            prop_assert_eq!(HlReply::decode(&r.encode()), Ok(r));
        }

        #[test]
        fn decode_arbitrary_never_panics(bytes in crate::decode::strategies::raw_packet(&[(8, 0)])) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                if let Ok(c) = HlCommand::decode(&p) {
                    // Flags may be any non-zero byte on the wire; everything else is exact.
                    prop_assert_eq!(c.encode().data_len(), p.data_len());
                    prop_assert_eq!(c.command_byte(), p.data()[0]);
                    let _ = c.fields();
                }
                if let Ok(r) = HlReply::decode(&p) {
                    let e = r.encode();
                    prop_assert_eq!(e.data(), p.data());
                }
            }
        }
    }
}
