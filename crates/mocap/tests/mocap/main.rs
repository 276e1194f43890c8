//! Integration tests of streamline-mocap: the real recordings in `shared/fixtures/` and the
//! clients against loopback servers.

mod bad_input;
mod natnet_crate;
mod natnet_fixtures;
mod natnet_loopback;
mod replay_record;
mod support;
mod vrpn_loopback;
