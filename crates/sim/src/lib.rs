//! `streamline-sim`: a fleet of simulated Crazyflies that a ground station cannot tell from
//! real ones where it matters.
//!
//! Each [`SimCrazyflie`] speaks CRTP like firmware 2026.08 (protocol 12, configurable down to
//! 7): the radio chip's acks, null packets and safelink ([`nrf`]); platform, link and console
//! services; parameters and logging with TOC v2 ([`params`], [`logging`]); the commander with
//! priorities, the high-level planner, the supervisor and its watchdogs ([`commander`]);
//! external positions, packed swarm broadcasts and the emergency stop. Underneath, a
//! deterministic fixed-step model flies it ([`dynamics`]), and [`fault`]s can silence its
//! radio, crash it, sag its battery, freeze its estimate or lose its packets.
//!
//! A [`Fleet`] steps many on one clock and puts them on the emulated dongle's
//! [`streamline_radio::Air`], so a dry run goes through the real driver, scheduler and CRTP
//! code; [`udp`] serves them to cflib over UDP (CrazySim's port convention); [`mocap`] is a
//! simulated motion-capture system reading their true poses.
//!
//! ```
//! use streamline_core::Timestamp;
//! use streamline_crtp::{Command, hl::HlCommand};
//! use streamline_sim::{AgentConfig, SimCrazyflie};
//!
//! let mut cf = SimCrazyflie::new(AgentConfig::default(), Timestamp::ZERO);
//! cf.handle_crtp(&HlCommand::takeoff(0.5, 2.0, 0, None).encode(), false);
//! cf.advance_to(Timestamp::from_millis(4000));
//! assert!((cf.body().pos[2] - 0.5).abs() < 0.05);
//! ```

#![deny(missing_docs)]

pub mod agent;
pub mod commander;
pub mod dynamics;
pub mod fault;
pub mod fleet;
pub mod logging;
pub mod mocap;
pub mod nrf;
pub mod params;
pub mod rng;
pub mod udp;

pub use agent::{AgentConfig, AgentSnapshot, AgentStats, PositionSensor, SimCrazyflie};
pub use fault::{Fault, FaultAction, FaultKind};
pub use fleet::{Fleet, FleetConfig, SharedAgent};
pub use mocap::{MocapBody, MocapConfig, MocapFrame, SimMocap};
pub use rng::SimRng;
pub use udp::{ServeError, ServeStats, UdpServer, UdpServerConfig, serve};
