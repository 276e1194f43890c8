//! `streamline-mocap`: where the station gets positions.
//!
//! Pose sources that feed [`streamline_core::PoseSource`]: a VRPN tracker client (Vicon
//! Tracker, Motive), an OptiTrack NatNet client, a replay of recordings, and a recorder.
//!
//! * [`vrpn`] and [`natnet`] are sans-IO codecs: bytes in, typed messages out, no sockets and
//!   no clock; they never panic on arbitrary input and their errors name the byte offset.
//! * [`pcapng`] reads the packet captures the NatNet fixtures come as, [`recording`] is our own
//!   recording format, [`replay`] plays either back at real or virtual time.
//! * [`client`] holds the network clients (a tokio task each, with blocking receive threads),
//!   [`uri`] the source URIs (`vrpn://`, `natnet://`, `replay://`, `sim`), and
//!   [`source_from_uri`] turns one into a running source.
//! * [`server`] is a small VRPN tracker server (the simulator's mocap over the network).
//! * [`echo`] summarises what a source streams, for `streamline mocap echo`.
//!
//! Every pose that leaves this crate is in the station's frame: metres, z up, quaternion
//! x, y, z, w (see [`streamline_core::pose`]); sources that stream y up are converted by the
//! [`streamline_core::FrameTransform`] given in their URI (`?frame=y-up`).
//!
//! ```
//! use streamline_mocap::uri::SourceUri;
//!
//! let uri: SourceUri = "vrpn://10.0.0.5".parse().unwrap();
//! assert_eq!(uri.to_string(), "vrpn://10.0.0.5:3883");
//! ```

pub mod client;
pub mod echo;
pub mod error;
pub mod natnet;
pub mod pcapng;
pub mod recording;
pub mod replay;
pub mod server;
pub mod source;
pub mod uri;
pub mod vrpn;
pub mod wire;

pub use echo::{EchoReport, echo_report, echo_until};
pub use error::DecodeError;
pub use source::{ReadFile, SourceError, record, source_from, source_from_uri};
