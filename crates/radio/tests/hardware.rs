//! Tests against a real Crazyradio; ignored in the default run.
//!
//! Plug in a Crazyradio PA or 2.0 (on Linux with the udev rule of
//! `streamline_radio::usb::UDEV_RULE`) and, for the scan test, power a Crazyflie on its
//! default channel 80, 2M, address E7E7E7E7E7. Then:
//!
//! ```text
//! cargo test -p streamline-radio --test hardware -- --ignored
//! ```
//!
//! Add `--test-threads=1` if a test reports the dongle busy: each test opens the same one.

use streamline_radio::crazyradio::{Crazyradio, RadioKind};
use streamline_radio::{Address, DataRate, list_dongles, open_by_index, open_by_serial};

fn open() -> Crazyradio<streamline_radio::RusbBackend> {
    let (backend, info) = open_by_index(0).expect("a Crazyradio must be plugged in");
    Crazyradio::new(backend, info).expect("driver init")
}

#[test]
#[ignore = "needs a Crazyradio"]
fn lists_the_dongle_with_its_serial() {
    let dongles = list_dongles().expect("USB available");
    assert!(!dongles.is_empty(), "no Crazyradio found");
    let first = &dongles[0];
    assert!(first.access_problem.is_none(), "{:?}", first.access_problem);
    let serial = first.serial.clone().expect("serial readable");
    let (backend, info) = open_by_serial(&serial).expect("open by serial");
    assert_eq!(info.serial.as_deref(), Some(serial.as_str()));
    drop(backend);
}

#[test]
#[ignore = "needs a Crazyradio"]
fn driver_initialises_and_reads_the_version() {
    let radio = open();
    let v = radio.version();
    eprintln!("{} firmware {v} ({})", radio.kind(), radio.info().location);
    match radio.kind() {
        RadioKind::CrazyradioPa => assert!(v.major() == 0 || v.major() >= 99),
        RadioKind::Crazyradio2 => assert!(v.major() >= 5),
    }
    assert_eq!(radio.settings().channel, 2);
}

#[test]
#[ignore = "needs a Crazyradio and a Crazyflie on 80/2M/E7E7E7E7E7"]
fn scan_finds_a_crazyflie_on_channel_80() {
    let mut radio = open();
    let found = radio
        .scan_channels(DataRate::Rate2M, Address::DEFAULT, 0..=100, &[0xFF])
        .expect("scan");
    assert!(found.contains(&80), "found {found:?}");
    radio.set_channel(80).expect("channel");
    let ack = radio.send_packet(&[0xFF]).expect("null packet");
    assert!(ack.received);
    // An idle Crazyflie acks a null packet with the empty-ack marker F3 or F7.
    assert_eq!(ack.payload().first().map(|b| b & 0xF3), Some(0xF3));
}
