//! Integration tests of streamline-mocap: the real recordings in `shared/fixtures/` and the
//! clients against loopback servers.

// Helpers outside `#[test]` functions unwrap too: in a test a panic is the failure report.
#![allow(clippy::unwrap_used)]

mod bad_input;
mod natnet_crate;
mod natnet_fixtures;
mod natnet_loopback;
mod natnet_threads;
mod replay_record;
mod support;
mod vrpn_loopback;
