//! Integration tests of streamline-mocap: the real recordings in `shared/fixtures/` and the
//! clients against loopback servers.

mod natnet_crate;
mod natnet_fixtures;
mod natnet_loopback;
mod support;
mod vrpn_loopback;
