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

pub mod command;
pub mod error;
pub mod packet;
pub mod wire;

pub use command::{Command, Describe, Field, Value};
pub use error::DecodeError;
pub use packet::{Header, MAX_DATA, MAX_PACKET, Packet, PacketError, port};
pub mod toc;
pub use toc::{MemoryTocCache, Step, Toc, TocCache, TocFetcher, TocInfo, TocItem};
pub mod log;
pub mod param;
pub use log::{LogBlockSpec, LogClient, LogEvent, LogType, LogValue};
pub use param::{ParamClient, ParamEvent, ParamKind, ParamValue};
