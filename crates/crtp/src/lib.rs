//! `streamline-crtp`: the Crazy RealTime Protocol without IO.
//!
//! Everything a ground station says to a Crazyflie, and everything it hears back, as typed
//! values with byte-exact encoders and decoders (`crazyflie-firmware` is the reference; see
//! `docs/protocol.md`). No sockets, no USB, no threads, no wall clock: state machines take the
//! current time as an argument and return what to send.
//!
//! ```
//! use streamline_crtp::{Packet, PacketError};
//!
//! let p = Packet::try_from(&[0xFF][..]).unwrap();
//! assert!(p.is_null());
//! // A generic setpoint of the wrong length would reboot the Crazyflie: it cannot be built.
//! assert!(matches!(
//!     Packet::new(7, 0, &[8, 0, 0]),
//!     Err(PacketError::GenericSetpointLength { .. })
//! ));
//! ```

#![deny(missing_docs)]

pub mod command;
pub mod console;
pub mod decode;
pub mod error;
pub mod hl;
pub mod link;
pub mod link_service;
pub mod localization;
pub mod log;
pub mod packet;
pub mod param;
pub mod pcap;
pub mod platform;
pub mod quat;
pub mod radio_types;
pub mod rpyt;
pub mod setpoint;
pub mod supervisor;
pub mod toc;
pub mod uri;
pub mod wire;

pub use command::{Command, Describe, Field, Value};
pub use error::DecodeError;
pub use link::{AckInfo, Link, LinkConfig, LinkEvent, LinkState, LinkStats};
pub use log::{LogBlockSpec, LogClient, LogEvent, LogType, LogValue};
pub use packet::{Header, MAX_DATA, MAX_PACKET, Packet, PacketError, port};
pub use param::{ParamClient, ParamEvent, ParamKind, ParamValue};
pub use pcap::{PcapError, PcapReader, PcapRecord, PcapWriter};
pub use toc::{MemoryTocCache, Step, Toc, TocCache, TocFetcher, TocInfo, TocItem};
