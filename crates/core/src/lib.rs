//! `streamline-core`: the types every Streamline crate shares, and the ports the control loop
//! talks to.
//!
//! This crate does no IO and never reads the wall clock. Time is a [`Timestamp`] handed in by the
//! caller; a [`Clock`] is the seam through which the edges (radio thread, simulator, control loop)
//! obtain one. [`VirtualClock`] is a clock that only moves when told to, for deterministic runs
//! and tests; the real monotonic clock lives at the IO edges (`streamline-radio`).
//!
//! [`pose`] holds the pose types (metres, z up, quaternions x-y-z-w) and the [`PoseSource`] port
//! the control loop reads motion capture through; [`PoseTable`] is the latest-value store the
//! sources (`streamline-mocap`, the simulator) publish into.
//!
//! ```
//! use std::time::Duration;
//! use streamline_core::{Clock, Timestamp, VirtualClock};
//!
//! let clock = VirtualClock::new();
//! clock.sleep(Duration::from_millis(10));
//! assert_eq!(clock.now(), Timestamp::from_millis(10));
//! ```

#![deny(missing_docs)]

pub mod pose;
pub mod time;

pub use time::{Clock, Timestamp, VirtualClock};

pub use pose::{
    BodyPose, BodyStats, FrameTransform, NamedPose, PoseFrame, PoseSource, PoseTable,
    PoseTableOptions, Quaternion, Vec3,
};
