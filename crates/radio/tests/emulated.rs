//! The driver end to end against the emulated dongle, and the emulated dongle against the
//! firmware's rules.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use proptest::prelude::*;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use streamline_core::{Clock, Timestamp, VirtualClock};
use streamline_radio::crazyradio::{
    Ard, Crazyradio, InlineMode, Power, RadioError, RadioKind, Target, request,
};
use streamline_radio::emulated::{
    AckReply, Air, EchoPeer, EmulatedConfig, EmulatedDongle, Peer, Personality, Timing,
    TransferKind, TransferRecord,
};
use streamline_radio::usb::{EP_IN, EP_OUT, UsbBackend, UsbError};
use streamline_radio::{Address, DataRate};

const T: Duration = Duration::from_millis(100);

fn addr(last: u8) -> Address {
    Address([0xE7, 0xE7, 0xE7, 0xE7, last])
}

fn target(channel: u8, rate: DataRate, last: u8) -> Target {
    Target {
        channel,
        rate,
        address: addr(last),
    }
}

fn dongle(config: EmulatedConfig) -> (EmulatedDongle, Air, Arc<VirtualClock>) {
    let clock = Arc::new(VirtualClock::new());
    let air = Air::new();
    let d = EmulatedDongle::new(config, clock.clone(), air.clone());
    (d, air, clock)
}

fn personality(p: Personality) -> EmulatedConfig {
    EmulatedConfig {
        personality: p,
        ..EmulatedConfig::default()
    }
}

fn radio(config: EmulatedConfig) -> (Crazyradio<EmulatedDongle>, Air, Arc<VirtualClock>) {
    let (d, air, clock) = dongle(config);
    let info = d.device_info();
    let mut r = Crazyradio::new(d, info).unwrap();
    r.backend_mut().take_transfer_log();
    (r, air, clock)
}

fn echo_at(air: &Air, at: Target) -> Arc<Mutex<EchoPeer>> {
    let (p, dynp) = EchoPeer::shared();
    air.add_peer(at, dynp);
    p
}

/// (request, value, index, data) of the control OUT transfers.
fn controls(log: &[TransferRecord]) -> Vec<(u8, u16, u16, Vec<u8>)> {
    log.iter()
        .filter(|r| r.kind == TransferKind::ControlOut)
        .map(|r| (r.request, r.value, r.index, r.data.clone()))
        .collect()
}

fn kinds(log: &[TransferRecord]) -> Vec<TransferKind> {
    log.iter().map(|r| r.kind).collect()
}

fn take(r: &mut Crazyradio<EmulatedDongle>) -> Vec<TransferRecord> {
    r.backend_mut().take_transfer_log()
}

#[test]
fn init_sequence_is_cflibs() {
    // Protocol reference §9.1, first row: same requests, same order, wIndex 0, 1000 ms.
    let (d, _air, _clock) = dongle(EmulatedConfig::default());
    let info = d.device_info();
    let mut r = Crazyradio::new(d, info).unwrap();
    let log = take(&mut r);
    let expected: Vec<(u8, u16, u16, Vec<u8>)> = vec![
        (0x03, 2, 0, vec![]),
        (0x01, 2, 0, vec![]),
        (0x20, 0, 0, vec![]),
        (0x02, 0, 0, vec![0xE7; 5]),
        (0x04, 3, 0, vec![]),
        (0x06, 3, 0, vec![]),
        (0x05, 0xA0, 0, vec![]),
        (0x10, 1, 0, vec![]),
    ];
    assert_eq!(controls(&log), expected);
    assert!(
        log.iter()
            .filter(|l| l.kind == TransferKind::ControlOut)
            .all(|l| l.timeout == Duration::from_millis(1000) && l.result.is_ok())
    );
    // Then the drain: IN reads until one times out, nothing else.
    let rest: Vec<_> = log.iter().skip(8).collect();
    assert!(!rest.is_empty());
    assert!(rest.iter().all(|l| l.kind == TransferKind::BulkIn));
    assert_eq!(rest.last().unwrap().result, Err(UsbError::Timeout));
    assert_eq!(r.version().to_string(), "99.55");
    assert_eq!(r.kind(), RadioKind::CrazyradioPa);
}

#[test]
fn settings_are_cached_as_cflib() {
    // §9.1 second row: channel and address sent, data rate not re-sent.
    let (mut r, _air, _clock) = radio(EmulatedConfig::default());
    r.set_channel(80).unwrap();
    r.set_address(addr(0x01)).unwrap();
    r.set_data_rate(DataRate::Rate2M).unwrap();
    assert_eq!(
        controls(&take(&mut r)),
        vec![
            (0x01, 80, 0, vec![]),
            (0x02, 0, 0, vec![0xE7, 0xE7, 0xE7, 0xE7, 0x01])
        ]
    );
    // Nothing changes, nothing is sent.
    r.set_channel(80).unwrap();
    r.set_address(addr(0x01)).unwrap();
    r.set_power(Power::ZeroDbm).unwrap();
    r.set_arc(3).unwrap();
    r.set_ard(Ard::AckPayloadBytes(32)).unwrap();
    r.set_ack_enable(true).unwrap();
    r.set_cont_carrier(false).unwrap();
    assert!(take(&mut r).is_empty());
    // Every request end to end: the dongle ends up holding what the driver says.
    r.set_power(Power::Minus12Dbm).unwrap();
    r.set_arc(7).unwrap();
    r.set_ard(Ard::Delay(1000)).unwrap();
    r.set_data_rate(DataRate::Rate250K).unwrap();
    assert_eq!(
        controls(&take(&mut r)),
        vec![
            (0x04, 1, 0, vec![]),
            (0x06, 7, 0, vec![]),
            (0x05, 3, 0, vec![]),
            (0x03, 0, 0, vec![])
        ]
    );
    let s = r.backend().state();
    assert_eq!(
        (s.channel, s.rate, s.address, s.power, s.arc, s.ard),
        (80, DataRate::Rate250K, addr(1), 1, 7, 3)
    );
    r.set_cont_carrier(true).unwrap();
    assert!(r.backend().state().cont_carrier);
    assert_eq!(r.send_packet(&[0xFF]), Err(RadioError::CarrierOn));
    assert_eq!(r.broadcast(&[0xFF]), Err(RadioError::CarrierOn));
    r.set_cont_carrier(false).unwrap();
    assert!(!r.backend().state().cont_carrier);
}

#[test]
fn out_of_range_settings_are_refused_before_sending() {
    let (mut r, _air, _clock) = radio(EmulatedConfig::default());
    assert!(matches!(
        r.set_channel(126),
        Err(RadioError::BadSetting { value: 126, .. })
    ));
    assert!(matches!(r.set_arc(16), Err(RadioError::BadSetting { .. })));
    assert!(matches!(
        r.set_ard(Ard::Delay(100)),
        Err(RadioError::BadSetting { .. })
    ));
    assert!(matches!(
        r.set_ard(Ard::AckPayloadBytes(33)),
        Err(RadioError::BadSetting { .. })
    ));
    assert_eq!(
        r.send_packet(&[0; 33]),
        Err(RadioError::PacketTooLong { len: 33 })
    );
    assert_eq!(r.send_packet(&[]), Err(RadioError::EmptyPacket));
    assert!(matches!(
        r.set_inline_mode(InlineMode::On),
        Err(RadioError::Unsupported(_))
    ));
    assert!(take(&mut r).is_empty(), "nothing went to the dongle");
    let msg = r.set_channel(200).unwrap_err().to_string();
    assert_eq!(
        msg,
        "radio channel = 200 is out of range (allowed: 0..=125)"
    );
}

#[test]
fn descriptor_checks() {
    let (d, _air, _clock) = dongle(EmulatedConfig::default());
    let mut info = d.device_info();
    info.product_id = 0x0101;
    assert!(matches!(
        Crazyradio::new(d, info),
        Err(RadioError::NotACrazyradio {
            product_id: 0x0101,
            ..
        })
    ));
    let (d, _air, _clock) = dongle(personality(Personality::CrazyradioPa {
        bcd_device: 0x0040,
    }));
    let info = d.device_info();
    let e = Crazyradio::new(d, info).unwrap_err();
    assert!(matches!(e, RadioError::VersionTooOld { .. }));
    assert!(e.to_string().contains("0.40 is too old"));
}

/// Does not ack the first `nacks` copies, then acks with `payload` at `rssi` dBm.
struct Stubborn {
    nacks: u32,
    payload: Vec<u8>,
    rssi: i16,
}

impl Peer for Stubborn {
    fn on_packet(&mut self, _now: Timestamp, _p: &[u8], _b: bool) -> Option<AckReply> {
        if self.nacks > 0 {
            self.nacks -= 1;
            return None;
        }
        Some(AckReply::new(&self.payload).with_rssi(self.rssi))
    }
}

#[test]
fn ack_decoded_like_cflib_vector() {
    // §9.1: `send_packet((0xFF,))` with IN `21 F7` -> ack, no power detector, retry 2, f7.
    let (mut r, air, _clock) = radio(EmulatedConfig::default());
    r.set_channel(80).unwrap();
    air.add_peer(
        target(80, DataRate::Rate2M, 0xE7),
        Arc::new(Mutex::new(Stubborn {
            nacks: 2,
            payload: vec![0xF7],
            rssi: -70,
        })),
    );
    take(&mut r);
    let ack = r.send_packet(&[0xFF]).unwrap();
    assert!(ack.received);
    assert!(!ack.power_detector);
    assert_eq!(ack.retries, 2);
    assert_eq!(ack.payload(), &[0xF7]);
    assert_eq!(ack.rssi_dbm, None);
    let log = take(&mut r);
    assert_eq!(
        kinds(&log),
        vec![TransferKind::BulkOut, TransferKind::BulkIn]
    );
    assert_eq!((log[0].endpoint, log[0].data.clone()), (0x01, vec![0xFF]));
    assert_eq!(
        (log[1].endpoint, log[1].data.clone()),
        (0x81, vec![0x21, 0xF7])
    );
    // A strong ack sets the power detector bit.
    air.add_peer(
        target(80, DataRate::Rate2M, 0x02),
        Arc::new(Mutex::new(Stubborn {
            nacks: 0,
            payload: vec![],
            rssi: -30,
        })),
    );
    r.set_address(addr(0x02)).unwrap();
    let ack = r.send_packet(&[0xFF]).unwrap();
    assert!(ack.received && ack.power_detector && ack.payload().is_empty());
    // Nobody there: the single byte 0x00 after ARC retries, decoded as "no ack".
    r.set_address(addr(0x03)).unwrap();
    take(&mut r);
    let ack = r.send_packet(&[0xFF]).unwrap();
    assert!(!ack.received);
    assert_eq!(take(&mut r)[1].data, vec![0x00]);
    assert_eq!(r.backend().stats().not_acked, 1);
}

#[test]
fn no_ack_path_never_reads_in() {
    let (mut r, air, _clock) = radio(EmulatedConfig::default());
    let p = echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    r.send_packet_no_ack(&[0x30, 1, 2]).unwrap();
    r.send_packet_no_ack(&[0x30, 3, 4]).unwrap();
    let log = take(&mut r);
    assert_eq!(
        kinds(&log),
        vec![
            TransferKind::ControlOut,
            TransferKind::BulkOut,
            TransferKind::BulkOut
        ]
    );
    assert_eq!((log[0].request, log[0].value), (request::ACK_ENABLE, 0));
    assert_eq!(p.lock().unwrap().received, 2);
    // The dongle produced no answer: a read would only time out, and spend its timeout.
    let mut buf = [0u8; 64];
    assert_eq!(
        r.backend_mut().bulk_in(EP_IN, &mut buf, T),
        Err(UsbError::Timeout)
    );
    // Back to acked traffic: ACK_ENABLE 1 first.
    take(&mut r);
    assert!(r.send_packet(&[0xFF]).unwrap().received);
    let log = take(&mut r);
    assert_eq!((log[0].request, log[0].value), (request::ACK_ENABLE, 1));
}

#[test]
fn read_timeout_on_an_acked_transfer_is_an_error() {
    let (mut r, _air, clock) = radio(EmulatedConfig::default());
    // PA command mode answers nothing in this emulation: the IN never comes.
    r.backend_mut()
        .control_out(request::SET_MODE, 1, 0, &[], T)
        .unwrap();
    let before = clock.now();
    assert_eq!(
        r.send_packet(&[0xFF]),
        Err(RadioError::Usb(UsbError::Timeout))
    );
    assert!(clock.now() - before >= r.timeouts().bulk_read);
}

#[test]
fn two_halves() {
    let (mut r, air, _clock) = radio(EmulatedConfig::default());
    let p = echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    let a = [0x61u8; 20];
    let b = [0x62u8; 20];
    r.send_two_no_ack(&a, &b).unwrap();
    let log = take(&mut r);
    let outs: Vec<_> = log
        .iter()
        .filter(|l| l.kind == TransferKind::BulkOut)
        .collect();
    assert_eq!(outs.len(), 1, "one transfer of 40 bytes");
    assert_eq!(outs[0].data.len(), 40);
    assert!(!log.iter().any(|l| l.kind == TransferKind::BulkIn));
    assert_eq!(p.lock().unwrap().log, vec![a.to_vec(), b.to_vec()]);
    // Short halves would be sent as one packet by the firmware: the driver splits them.
    p.lock().unwrap().log.clear();
    r.send_two_no_ack(&[1; 10], &[2; 10]).unwrap();
    assert_eq!(p.lock().unwrap().log, vec![vec![1; 10], vec![2; 10]]);
    assert_eq!(
        r.send_two_no_ack(&[1; 10], &[2; 11]),
        Err(RadioError::UnequalHalves {
            first: 10,
            second: 11
        })
    );
    // The firmware rule itself: an odd length loses its last byte; with ack on, 32 max.
    p.lock().unwrap().log.clear();
    let d = r.backend_mut();
    d.bulk_out(EP_OUT, &[9; 33], T).unwrap();
    assert_eq!(p.lock().unwrap().log, vec![vec![9; 16], vec![9; 16]]);
    d.control_out(request::ACK_ENABLE, 1, 0, &[], T).unwrap();
    p.lock().unwrap().log.clear();
    d.bulk_out(EP_OUT, &[0xF0; 40], T).unwrap();
    assert_eq!(p.lock().unwrap().log, vec![vec![0xF0; 32]]);
    let mut buf = [0u8; 64];
    let n = d.bulk_in(EP_IN, &mut buf, T).unwrap();
    assert_eq!(n, 33, "status + 32-byte echo");
}

#[test]
fn double_packet_needs_99_55() {
    let (mut r, _air, _clock) = radio(personality(Personality::CrazyradioPa {
        bcd_device: 0x0053,
    }));
    assert!(matches!(
        r.send_two_no_ack(&[1; 20], &[2; 20]),
        Err(RadioError::Unsupported(_))
    ));
    // And the old firmware really cuts a long no-ack OUT to 32 bytes.
    let (d, air, _clock) = dongle(personality(Personality::CrazyradioPa {
        bcd_device: 0x0053,
    }));
    let mut d = d;
    let p = echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    d.control_out(request::ACK_ENABLE, 0, 0, &[], T).unwrap();
    d.bulk_out(EP_OUT, &[5; 40], T).unwrap();
    assert_eq!(p.lock().unwrap().log, vec![vec![5; 32]]);
}

#[test]
fn broadcast_reaches_all_peers_on_the_channel_only() {
    let (mut r, air, _clock) = radio(EmulatedConfig::default());
    let a = echo_at(&air, target(80, DataRate::Rate2M, 1));
    let b = echo_at(&air, target(80, DataRate::Rate2M, 2));
    let other_channel = echo_at(&air, target(81, DataRate::Rate2M, 1));
    let other_rate = echo_at(&air, target(80, DataRate::Rate1M, 1));
    r.set_channel(80).unwrap();
    take(&mut r);
    r.broadcast(&[0x7C, 0]).unwrap();
    let log = take(&mut r);
    assert_eq!(
        controls(&log),
        vec![
            (0x02, 0, 0, vec![0xFF, 0xE7, 0xE7, 0xE7, 0xE7]),
            (0x10, 0, 0, vec![])
        ]
    );
    assert!(!log.iter().any(|l| l.kind == TransferKind::BulkIn));
    for p in [&a, &b] {
        let p = p.lock().unwrap();
        assert_eq!((p.broadcasts, p.received), (1, 0));
    }
    for p in [&other_channel, &other_rate] {
        assert!(p.lock().unwrap().log.is_empty());
    }
    // Two packets in one transfer.
    r.broadcast_two(&[0x6E; 20], &[0x6F; 20]).unwrap();
    assert_eq!(kinds(&take(&mut r)), vec![TransferKind::BulkOut]);
    assert_eq!(b.lock().unwrap().log[1..], [vec![0x6E; 20], vec![0x6F; 20]]);
    assert!(other_channel.lock().unwrap().log.is_empty());
    // A second broadcast costs no control request.
    r.broadcast(&[0x7C, 1]).unwrap();
    assert_eq!(kinds(&take(&mut r)), vec![TransferKind::BulkOut]);
    // Broadcast with ack enabled: nobody acks, every retry reaches every peer.
    let ack = r.send_packet(&[0x7C, 2]).unwrap();
    assert!(!ack.received);
    assert_eq!(
        a.lock().unwrap().broadcasts,
        4 + 4,
        "4 broadcasts so far, then first try + ARC 3 retries"
    );
}

#[test]
fn send_to_switches_targets_with_cached_settings() {
    let (mut r, air, clock) = radio(EmulatedConfig::default());
    let ta = target(80, DataRate::Rate2M, 1);
    let tb = target(80, DataRate::Rate2M, 2);
    let a = echo_at(&air, ta);
    let b = echo_at(&air, tb);
    assert!(r.send_to(&ta, &[0xF0, 1]).unwrap().received);
    assert_eq!(
        controls(&take(&mut r)),
        vec![(0x01, 80, 0, vec![]), (0x02, 0, 0, addr(1).0.to_vec())]
    );
    let t0 = clock.now();
    let ack = r.send_to(&ta, &[0xF0, 2]).unwrap();
    assert_eq!(ack.payload(), &[0xF0, 2]);
    assert!(controls(&take(&mut r)).is_empty(), "same target: no setup");
    assert_eq!(
        clock.now() - t0,
        Duration::from_millis(1),
        "one bulk round trip"
    );
    let t0 = clock.now();
    assert!(r.send_to(&tb, &[0xF0, 3]).unwrap().received);
    assert_eq!(controls(&take(&mut r)).len(), 1, "only the address changes");
    assert_eq!(
        clock.now() - t0,
        Duration::from_millis(2),
        "setup + round trip"
    );
    assert_eq!(a.lock().unwrap().received, 2);
    assert_eq!(b.lock().unwrap().received, 1);
}

#[test]
fn scan_finds_exactly_the_peer_channels() {
    let (mut r, air, _clock) = radio(EmulatedConfig::default());
    for ch in [10, 47, 80, 125] {
        echo_at(&air, target(ch, DataRate::Rate2M, 0xE7));
    }
    echo_at(&air, target(30, DataRate::Rate2M, 0x01)); // other address
    echo_at(&air, target(31, DataRate::Rate1M, 0xE7)); // other rate
    take(&mut r);
    let found = r
        .scan_channels(DataRate::Rate2M, Address::DEFAULT, 0..=125, &[0xFF])
        .unwrap();
    assert_eq!(found, vec![10, 47, 80, 125]);
    let log = take(&mut r);
    // cflib's software scan: one SET_RADIO_CHANNEL and one packet per channel (the first
    // channel may be cached).
    let outs = log
        .iter()
        .filter(|l| l.kind == TransferKind::BulkOut)
        .count();
    assert_eq!(outs, 126);
    assert!(
        log.iter()
            .filter(|l| l.kind == TransferKind::BulkOut)
            .all(|l| l.data == vec![0xFF])
    );
    let found = r
        .scan_channels(DataRate::Rate1M, Address::DEFAULT, 0..=125, &[0xFF])
        .unwrap();
    assert_eq!(found, vec![31]);
    // A Crazyradio 2.0 skips the channels it cannot transmit on.
    let (mut r2, air2, _clock) = radio(personality(Personality::CR2));
    for ch in [10, 100, 110] {
        echo_at(&air2, target(ch, DataRate::Rate2M, 0xE7));
    }
    let found = r2
        .scan_channels(DataRate::Rate2M, Address::DEFAULT, 0..=125, &[0xFF])
        .unwrap();
    assert_eq!(found, vec![10, 100]);
}

#[test]
fn firmware_scan_requests() {
    let (mut d, air, _clock) = dongle(EmulatedConfig::default());
    for ch in [4, 5, 80] {
        echo_at(&air, target(ch, DataRate::Rate2M, 0xE7));
    }
    // At 2M the PA scans every 2nd channel: 5 is skipped. Stop is capped at 125.
    d.control_out(request::CHANNEL_SCAN, 0, 300, &[0xFF], T)
        .unwrap();
    let mut buf = [0u8; 64];
    let n = d
        .control_in(request::CHANNEL_SCAN, 0, 0, &mut buf, T)
        .unwrap();
    assert_eq!(&buf[..n], &[4, 80]);
    assert_eq!(d.state().channel, 124, "left on the last scanned channel");
    d.control_out(request::SET_DATA_RATE, 1, 0, &[], T).unwrap();
    d.control_out(request::CHANNEL_SCAN, 0, 10, &[0xFF], T)
        .unwrap();
    let n = d
        .control_in(request::CHANNEL_SCAN, 0, 0, &mut buf, T)
        .unwrap();
    assert_eq!(n, 0, "nobody at 1M");
    assert_eq!(
        d.control_out(request::CHANNEL_SCAN, 0, 10, &[], T),
        Err(UsbError::Stall)
    );
    // At most 63 results.
    let (mut d, air, _clock) = dongle(EmulatedConfig::default());
    d.control_out(request::SET_DATA_RATE, 1, 0, &[], T).unwrap();
    for ch in 0..=125 {
        echo_at(&air, target(ch, DataRate::Rate1M, 0xE7));
    }
    d.control_out(request::CHANNEL_SCAN, 0, 125, &[0xFF], T)
        .unwrap();
    let n = d
        .control_in(request::CHANNEL_SCAN, 0, 0, &mut buf, T)
        .unwrap();
    assert_eq!(n, 63);
    assert_eq!(buf[62], 62);
}

#[test]
fn pa_ignores_out_of_range_values_like_the_firmware() {
    let (mut d, _air, _clock) = dongle(EmulatedConfig::default());
    let s0 = d.state();
    d.control_out(request::SET_RADIO_CHANNEL, 126, 0, &[], T)
        .unwrap();
    d.control_out(request::SET_DATA_RATE, 3, 0, &[], T).unwrap();
    assert_eq!(d.state(), s0, "ignored, still acked");
    // radioSetChannel takes a char: the low byte of wValue.
    d.control_out(request::SET_RADIO_CHANNEL, 0x0105, 0, &[], T)
        .unwrap();
    assert_eq!(d.state().channel, 5);
    // radioSetPower masks with 3; ARC keeps its byte, the radio uses the low nibble.
    d.control_out(request::SET_RADIO_POWER, 6, 0, &[], T)
        .unwrap();
    assert_eq!(d.state().power, 2);
    d.control_out(request::SET_RADIO_ARC, 16, 0, &[], T)
        .unwrap();
    assert_eq!(d.state().arc, 16);
    let before = d.stats().attempts;
    d.bulk_out(EP_OUT, &[0xFF], T).unwrap();
    assert_eq!(d.stats().attempts - before, 1, "ARC 16 means no retries");
    // Address: exactly 5 bytes or stall.
    for len in [0usize, 3, 4, 6] {
        assert_eq!(
            d.control_out(request::SET_RADIO_ADDRESS, 0, 0, &vec![1; len], T),
            Err(UsbError::Stall),
            "wLength {len}"
        );
    }
    d.control_out(request::SET_RADIO_ADDRESS, 0, 0, &[1, 2, 3, 4, 5], T)
        .unwrap();
    assert_eq!(d.state().address, Address([1, 2, 3, 4, 5]));
    // Unknown requests and the Crazyradio 2.0 extensions stall on a PA.
    for req in [0x00, 0x07, 0x23, 0x24, 0x30, 0x77] {
        assert_eq!(
            d.control_out(req, 1, 0, &[], T),
            Err(UsbError::Stall),
            "request {req:#x}"
        );
    }
    // Setters sent as IN requests are executed too (main.c ignores bmRequestType there).
    let mut buf = [0u8; 4];
    assert_eq!(
        d.control_in(request::SET_RADIO_CHANNEL, 40, 0, &mut buf, T),
        Ok(0)
    );
    assert_eq!(d.state().channel, 40);
    assert_eq!(
        d.control_in(request::SET_MODE, 1, 0, &mut buf, T),
        Err(UsbError::Stall)
    );
    // After LAUNCH_BOOTLOADER the dongle has left the bus.
    d.control_out(request::LAUNCH_BOOTLOADER, 0, 0, &[], T)
        .unwrap();
    assert_eq!(d.bulk_out(EP_OUT, &[0xFF], T), Err(UsbError::NoDevice));
    assert_eq!(
        d.control_out(request::SET_RADIO_CHANNEL, 1, 0, &[], T),
        Err(UsbError::NoDevice)
    );
}

#[test]
fn continuous_carrier_holds_bulk_out() {
    let (mut d, air, clock) = dongle(EmulatedConfig::default());
    let p = echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    d.control_out(request::SET_CONT_CARRIER, 1, 0, &[], T)
        .unwrap();
    assert_eq!(
        d.bulk_out(EP_OUT, &[0xFF], T),
        Ok(1),
        "fills the endpoint buffer"
    );
    let t0 = clock.now();
    assert_eq!(d.bulk_out(EP_OUT, &[0xFF], T), Err(UsbError::Timeout));
    assert!(clock.now() - t0 >= T);
    assert_eq!(p.lock().unwrap().received, 0);
    let mut buf = [0u8; 64];
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Err(UsbError::Timeout));
    d.control_out(request::SET_CONT_CARRIER, 0, 0, &[], T)
        .unwrap();
    assert_eq!(
        p.lock().unwrap().received,
        1,
        "held packet sent when the carrier stops"
    );
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Ok(2));
    assert_eq!(&buf[..2], &[0x03, 0xF3]);
}

#[test]
fn pa_overwrites_an_unread_answer_cr2_keeps_it() {
    for (p, expect) in [(Personality::PA, 0x02u8), (Personality::CR2, 0x01)] {
        let (mut d, air, _clock) = dongle(personality(p));
        echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
        d.bulk_out(EP_OUT, &[0xF0, 0x01], T).unwrap();
        d.bulk_out(EP_OUT, &[0xF0, 0x02], T).unwrap();
        let mut buf = [0u8; 64];
        let n = d.bulk_in(EP_IN, &mut buf, T).unwrap();
        assert_eq!(buf[n - 1], expect, "{p:?}");
        assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Err(UsbError::Timeout));
    }
}

#[test]
fn init_drains_a_stale_answer() {
    let (mut d, air, _clock) = dongle(personality(Personality::CR2));
    echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    d.bulk_out(EP_OUT, &[0xF0, 0xAA], T).unwrap(); // left unread by "a previous program"
    let info = d.device_info();
    let mut r = Crazyradio::new(d, info).unwrap();
    let ack = r.send_packet(&[0xF0, 0xBB]).unwrap();
    assert_eq!(ack.payload(), &[0xF0, 0xBB]);
}

#[test]
fn crazyradio2_quirks() {
    let (mut d, air, _clock) = dongle(personality(Personality::CR2));
    let p = echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    let mut buf = [0u8; 64];
    // Channel above 100: accepted, nothing transmitted, 0x00 even without ack.
    d.control_out(request::SET_RADIO_CHANNEL, 110, 0, &[], T)
        .unwrap();
    d.bulk_out(EP_OUT, &[0xFF], T).unwrap();
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Ok(1));
    assert_eq!(buf[0], 0);
    d.control_out(request::ACK_ENABLE, 0, 0, &[], T).unwrap();
    d.bulk_out(EP_OUT, &[0xFF], T).unwrap();
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Ok(1));
    assert_eq!(p.lock().unwrap().received, 0);
    // 250K: the same.
    d.control_out(request::SET_RADIO_CHANNEL, 2, 0, &[], T)
        .unwrap();
    d.control_out(request::ACK_ENABLE, 1, 0, &[], T).unwrap();
    d.control_out(request::SET_DATA_RATE, 0, 0, &[], T).unwrap();
    d.bulk_out(EP_OUT, &[0xFF], T).unwrap();
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Ok(1));
    assert_eq!(buf[0], 0);
    d.control_out(request::SET_DATA_RATE, 2, 0, &[], T).unwrap();
    d.bulk_out(EP_OUT, &[0xFF], T).unwrap();
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Ok(2));
    assert_eq!(p.lock().unwrap().received, 1);
    // ARD ignored; a short address is ignored, not stalled; unknown requests stall.
    let s = d.state();
    d.control_out(request::SET_RADIO_ARD, 0x05, 0, &[], T)
        .unwrap();
    d.control_out(request::SET_RADIO_ADDRESS, 0, 0, &[1, 2, 3], T)
        .unwrap();
    assert_eq!(d.state(), s);
    assert_eq!(d.control_out(0x77, 0, 0, &[], T), Err(UsbError::Stall));
    // Inline mode values: 0..=2 on 5.4, 3 stalls; 2 stalls before 5.3.
    assert_eq!(
        d.control_out(request::SET_INLINE_MODE, 3, 0, &[], T),
        Err(UsbError::Stall)
    );
    d.control_out(request::SET_INLINE_MODE, 1, 0, &[], T)
        .unwrap();
    assert_eq!(d.state().inline, 1);
    // A classic setter ends inline mode.
    d.control_out(request::SET_RADIO_CHANNEL, 3, 0, &[], T)
        .unwrap();
    assert_eq!(d.state().inline, 0);
    let (mut old, _air, _clock) =
        dongle(personality(Personality::Crazyradio2 { bcd_device: 0x0502 }));
    assert_eq!(
        old.control_out(request::SET_INLINE_MODE, 2, 0, &[], T),
        Err(UsbError::Stall)
    );
    assert_eq!(
        old.control_out(request::SET_INLINE_MODE, 1, 0, &[], T),
        Ok(0)
    );
}

#[test]
fn crazyradio2_driver_refuses_what_it_cannot_send() {
    let (mut r, _air, _clock) = radio(personality(Personality::CR2));
    assert_eq!(r.kind(), RadioKind::Crazyradio2);
    assert!(matches!(
        r.set_channel(101),
        Err(RadioError::BadSetting { value: 101, .. })
    ));
    assert!(matches!(
        r.set_data_rate(DataRate::Rate250K),
        Err(RadioError::Unsupported(_))
    ));
    let (mut r, _air, _clock) = radio(personality(Personality::Crazyradio2 { bcd_device: 0x0500 }));
    assert!(matches!(
        r.set_inline_mode(InlineMode::On),
        Err(RadioError::Unsupported(_))
    ));
}

#[test]
fn crazyradio2_inline_round_trip() {
    let (mut r, air, clock) = radio(personality(Personality::CR2));
    let ta = target(80, DataRate::Rate2M, 1);
    let tb = target(90, DataRate::Rate1M, 2);
    let a = echo_at(&air, ta);
    let b = echo_at(&air, tb);
    r.set_inline_mode(InlineMode::OnWithRssi).unwrap();
    assert_eq!(
        controls(&take(&mut r)),
        vec![(request::SET_INLINE_MODE, 2, 0, vec![])]
    );
    let t0 = clock.now();
    for i in 0..4u8 {
        let (t, payload) = if i % 2 == 0 {
            (ta, 0x10 + i)
        } else {
            (tb, 0x20 + i)
        };
        let ack = r.send_to(&t, &[0xF0, payload]).unwrap();
        assert!(ack.received);
        assert_eq!(ack.payload(), &[0xF0, payload]);
        assert_eq!(ack.rssi_dbm, Some(AckReply::DEFAULT_RSSI_DBM));
        assert!(ack.power_detector);
    }
    assert_eq!(
        clock.now() - t0,
        Duration::from_millis(4),
        "no setup transactions"
    );
    let log = take(&mut r);
    assert!(controls(&log).is_empty());
    let first_out = &log[0];
    assert_eq!(first_out.kind, TransferKind::BulkOut);
    assert_eq!(
        first_out.data,
        vec![10, 0x12, 80, 0xE7, 0xE7, 0xE7, 0xE7, 0x01, 0xF0, 0x10]
    );
    assert_eq!(log[1].data, vec![5, 0x01 | 0x02, 40, 0xF0, 0x10]);
    assert_eq!(log[2].data[..3], [10, 0x11, 90]);
    assert_eq!(a.lock().unwrap().received, 2);
    assert_eq!(b.lock().unwrap().received, 2);
    // No-ack inline packets still get an answer, which the driver consumes.
    r.send_packet_no_ack(&[0x7C, 0]).unwrap();
    assert_eq!(
        kinds(&take(&mut r)),
        vec![TransferKind::BulkOut, TransferKind::BulkIn]
    );
    // Broadcast in inline mode: every peer on the channel, the answer consumed.
    r.set_channel(80).unwrap();
    r.set_data_rate(DataRate::Rate2M).unwrap();
    let other = echo_at(&air, target(80, DataRate::Rate2M, 7));
    r.broadcast(&[0x7C, 1]).unwrap();
    assert_eq!(a.lock().unwrap().broadcasts, 1);
    assert_eq!(other.lock().unwrap().broadcasts, 1);
    assert_eq!(b.lock().unwrap().broadcasts, 0);
    let log = take(&mut r);
    assert_eq!(
        kinds(&log),
        vec![TransferKind::BulkOut, TransferKind::BulkIn]
    );
    assert_eq!(
        log[0].data[..8],
        [10, 0x02, 80, 0xFF, 0xE7, 0xE7, 0xE7, 0xE7]
    );
    r.set_address(addr(2)).unwrap();
    r.set_data_rate(DataRate::Rate1M).unwrap();
    // Inline settings stick; turning inline off pushes what changed since the last packet.
    r.set_channel(30).unwrap();
    assert!(take(&mut r).is_empty());
    r.set_inline_mode(InlineMode::Off).unwrap();
    assert_eq!(
        controls(&take(&mut r)),
        vec![
            (request::SET_INLINE_MODE, 0, 0, vec![]),
            (0x03, 1, 0, vec![]),
            (0x01, 30, 0, vec![]),
            (0x02, 0, 0, addr(2).0.to_vec())
        ]
    );
    let s = r.backend().state();
    assert_eq!(
        (s.channel, s.rate, s.address),
        (30, DataRate::Rate1M, addr(2))
    );
    assert!(r.send_packet(&[0xFF]).is_ok());
}

#[test]
fn inline_without_rssi_and_rejected_settings() {
    let (mut r, air, _clock) = radio(personality(Personality::CR2));
    let ta = target(5, DataRate::Rate2M, 1);
    echo_at(&air, ta);
    r.set_inline_mode(InlineMode::On).unwrap();
    let ack = r.send_to(&ta, &[0xF0, 9]).unwrap();
    assert_eq!((ack.payload(), ack.rssi_dbm), (&[0xF0, 9][..], None));
    // Malformed inline OUT (bad rate bits) straight to the dongle: flagged invalid.
    let d = r.backend_mut();
    d.bulk_out(EP_OUT, &[9, 0x00, 5, 0xE7, 0xE7, 0xE7, 0xE7, 1, 0xFF], T)
        .unwrap();
    let mut buf = [0u8; 64];
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Ok(2));
    assert_eq!(&buf[..2], &[2, 0x04]);
}

fn loss_run(seed: u64) -> (Vec<bool>, Vec<u8>) {
    let (mut r, air, _clock) = radio(EmulatedConfig {
        packet_loss: 0.2,
        ack_loss: 0.1,
        seed,
        record_transfers: false,
        timing: Timing::ZERO,
        ..EmulatedConfig::default()
    });
    echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    r.set_arc(0).unwrap();
    let mut acks = Vec::new();
    for _ in 0..5000 {
        acks.push(r.send_packet(&[0xFF]).unwrap().received);
    }
    r.set_arc(3).unwrap();
    let mut retries = Vec::new();
    for _ in 0..5000 {
        let a = r.send_packet(&[0xFF]).unwrap();
        retries.push(if a.received { a.retries } else { 255 });
    }
    (acks, retries)
}

#[test]
fn loss_statistics_match_and_are_deterministic() {
    let (acks, retries) = loss_run(1234);
    // P(ack) with no retries = (1 - 0.2) * (1 - 0.1) = 0.72; 5000 draws: sd ~ 0.0063.
    let rate = acks.iter().filter(|&&a| a).count() as f64 / acks.len() as f64;
    assert!((rate - 0.72).abs() < 0.03, "ack rate {rate}");
    // With ARC 3: attempt k succeeds with q = 0.72: P(retries = k) = q (1-q)^k.
    let q: f64 = 0.72;
    for k in 0..4u8 {
        let expect = q * (1.0 - q).powi(i32::from(k));
        let got = retries.iter().filter(|&&r| r == k).count() as f64 / 5000.0;
        assert!(
            (got - expect).abs() < 0.03,
            "retries {k}: {got} vs {expect}"
        );
    }
    let lost = retries.iter().filter(|&&r| r == 255).count() as f64 / 5000.0;
    assert!((lost - (1.0 - q).powi(4)).abs() < 0.01, "lost {lost}");
    // Same seed, same run; other seed, other run.
    assert_eq!(loss_run(1234), (acks.clone(), retries.clone()));
    assert_ne!(loss_run(99).0, acks);
}

#[test]
fn transfer_time_is_spent_on_the_clock() {
    let clock = Arc::new(VirtualClock::new());
    let d = EmulatedDongle::new(EmulatedConfig::default(), clock.clone(), Air::new());
    let info = d.device_info();
    let mut r = Crazyradio::new(d, info).unwrap();
    // 8 control requests at 1 ms, then one 1 ms drain read that times out.
    assert_eq!(clock.now(), Timestamp::from_millis(9));
    // No ack after ARC 3: 1 ms round trip + 3 retries of the 2M/32-byte ARD (500 us).
    let t0 = clock.now();
    assert!(!r.send_packet(&[0xFF]).unwrap().received);
    assert_eq!(clock.now() - t0, Duration::from_micros(2500));
    // Zero timing: nothing spent.
    let clock = Arc::new(VirtualClock::new());
    let d = EmulatedDongle::new(
        EmulatedConfig {
            timing: Timing::ZERO,
            ..EmulatedConfig::default()
        },
        clock.clone(),
        Air::new(),
    );
    let info = d.device_info();
    let mut r = Crazyradio::with_timeouts(
        d,
        info,
        streamline_radio::Timeouts {
            drain_read: Duration::ZERO,
            ..Default::default()
        },
    )
    .unwrap();
    r.send_packet(&[0xFF]).unwrap();
    assert_eq!(clock.now(), Timestamp::ZERO);
}

#[test]
fn peers_see_air_time() {
    struct Clocked(Vec<Timestamp>);
    impl Peer for Clocked {
        fn on_packet(&mut self, now: Timestamp, _p: &[u8], _b: bool) -> Option<AckReply> {
            self.0.push(now);
            None
        }
    }
    let (mut r, air, clock) = radio(EmulatedConfig::default());
    let p = Arc::new(Mutex::new(Clocked(Vec::new())));
    air.add_peer(target(2, DataRate::Rate2M, 0xE7), p.clone());
    let t0 = clock.now();
    r.send_packet(&[0xFF]).unwrap();
    let seen = p.lock().unwrap().0.clone();
    assert_eq!(seen.len(), 4);
    assert_eq!(seen[1] - seen[0], Duration::from_micros(500));
    assert!(seen[0] >= t0 && *seen.last().unwrap() <= clock.now());
}

#[derive(Debug, Clone)]
enum Op {
    ControlOut(u8, u16, u16, Vec<u8>),
    ControlIn(u8, u16, u16, usize),
    BulkOut(u8, Vec<u8>),
    BulkIn(u8, usize),
}

fn op() -> impl Strategy<Value = Op> {
    let req = prop_oneof![0u8..=0x30, Just(0xFF), any::<u8>()];
    let value = prop_oneof![0u16..=300, any::<u16>()];
    prop_oneof![
        (
            req.clone(),
            value.clone(),
            value.clone(),
            prop::collection::vec(any::<u8>(), 0..70)
        )
            .prop_map(|(r, v, i, d)| Op::ControlOut(r, v, i, d)),
        (req, value.clone(), value, 0usize..80).prop_map(|(r, v, i, n)| Op::ControlIn(r, v, i, n)),
        (
            prop_oneof![Just(EP_OUT), any::<u8>()],
            prop::collection::vec(any::<u8>(), 0..150)
        )
            .prop_map(|(e, d)| Op::BulkOut(e, d)),
        (prop_oneof![Just(EP_IN), any::<u8>()], 0usize..80).prop_map(|(e, n)| Op::BulkIn(e, n)),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn emulated_dongle_never_panics(
        cr2 in any::<bool>(),
        seed in any::<u64>(),
        ops in prop::collection::vec(op(), 0..60),
    ) {
        let config = EmulatedConfig {
            personality: if cr2 { Personality::CR2 } else { Personality::PA },
            packet_loss: 0.1,
            ack_loss: 0.1,
            seed,
            ..EmulatedConfig::default()
        };
        let (mut d, air, _clock) = dongle(config);
        echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
        echo_at(&air, target(80, DataRate::Rate1M, 0xE7));
        for op in ops {
            match op {
                Op::ControlOut(r, v, i, data) => { let _ = d.control_out(r, v, i, &data, T); }
                Op::ControlIn(r, v, i, n) => {
                    let mut buf = vec![0u8; n];
                    if let Ok(got) = d.control_in(r, v, i, &mut buf, T) {
                        prop_assert!(got <= n);
                    }
                }
                Op::BulkOut(e, data) => { let _ = d.bulk_out(e, &data, T); }
                Op::BulkIn(e, n) => {
                    let mut buf = vec![0u8; n];
                    if let Ok(got) = d.bulk_in(e, &mut buf, T) {
                        prop_assert!(got <= n && got >= 1);
                    }
                }
            }
            let s = d.state();
            // The Crazyradio 2.0's scan and inline header tune any channel; the PA never
            // leaves 0..=125.
            prop_assert!((cr2 || s.channel <= 125) && s.power <= 3 && s.inline <= 2);
        }
    }

    #[test]
    fn driver_survives_random_traffic(seed in any::<u64>(), cmds in prop::collection::vec((0u8..8, any::<u8>(), prop::collection::vec(any::<u8>(), 1..33)), 0..40)) {
        let (mut r, air, _clock) = radio(EmulatedConfig { seed, packet_loss: 0.3, ack_loss: 0.3, ..EmulatedConfig::default() });
        echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
        for (kind, x, data) in cmds {
            let res = match kind {
                0 => r.send_packet(&data).map(|_| ()),
                1 => r.send_packet_no_ack(&data),
                2 => r.broadcast(&data),
                3 => r.set_channel(x).map(|_| ()),
                4 => r.set_arc(x).map(|_| ()),
                5 => r.send_two_no_ack(&data, &data),
                6 => r.send_to(&target(x % 126, DataRate::Rate2M, x), &data).map(|_| ()),
                _ => r.set_address(addr(x)),
            };
            // Only range errors are acceptable; the emulated USB never fails here.
            if let Err(e) = res {
                prop_assert!(matches!(e, RadioError::BadSetting { .. }), "{e}");
            }
        }
    }
}

#[test]
fn crazyradio2_reassembles_full_usb_packets() {
    let (mut d, air, _clock) = dongle(personality(Personality::CR2));
    let p = echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    d.control_out(request::ACK_ENABLE, 0, 0, &[], T).unwrap();
    // Exactly 64 bytes: "more follows", nothing sent yet.
    d.bulk_out(EP_OUT, &[1; 64], T).unwrap();
    assert!(p.lock().unwrap().log.is_empty());
    // The next transfer completes it: 64 + 2 bytes, halves of 33 (cut to 32 on air).
    d.bulk_out(EP_OUT, &[2; 2], T).unwrap();
    let mut second = vec![1; 31];
    second.push(2);
    assert_eq!(p.lock().unwrap().log, vec![vec![1; 32], second]);
    // The driver never sends 2 x 32 in one transfer to a Crazyradio 2.0.
    let (mut r, air, _clock) = radio(personality(Personality::CR2));
    let p = echo_at(&air, target(2, DataRate::Rate2M, 0xE7));
    r.send_two_no_ack(&[3; 32], &[4; 32]).unwrap();
    assert_eq!(p.lock().unwrap().log, vec![vec![3; 32], vec![4; 32]]);
    r.send_two_no_ack(&[5; 31], &[6; 31]).unwrap();
    let outs = take(&mut r)
        .iter()
        .filter(|l| l.kind == TransferKind::BulkOut)
        .count();
    assert_eq!(outs, 3, "2 x 32 as two transfers, 2 x 31 as one");
}

#[test]
fn crazyradio2_inline_answers_queue_and_extensions() {
    let (mut d, air, _clock) = dongle(personality(Personality::CR2));
    echo_at(&air, target(7, DataRate::Rate2M, 1));
    d.control_out(request::SET_INLINE_MODE, 1, 0, &[], T)
        .unwrap();
    for i in 0..3u8 {
        d.bulk_out(
            EP_OUT,
            &[10, 0x12, 7, 0xE7, 0xE7, 0xE7, 0xE7, 1, 0xF0, i],
            T,
        )
        .unwrap();
    }
    let mut buf = [0u8; 64];
    for i in 0..3u8 {
        let n = d.bulk_in(EP_IN, &mut buf, T).unwrap();
        assert_eq!(&buf[..n], &[4, 0x03, 0xF0, i], "answers in order");
    }
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Err(UsbError::Timeout));
    // Unsendable inline settings still apply, and are flagged.
    d.bulk_out(EP_OUT, &[9, 0x12, 120, 0xE7, 0xE7, 0xE7, 0xE7, 1, 0xFF], T)
        .unwrap();
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Ok(2));
    assert_eq!(&buf[..2], &[2, 0x04]);
    assert_eq!(d.state().requested_channel, 120);
    // Sniffer drop count, radio mode, loss simulation.
    assert_eq!(d.control_in(0x26, 0, 0, &mut buf[..8], T), Ok(4));
    assert_eq!(
        d.control_out(request::SET_RADIO_MODE, 2, 0, &[], T),
        Err(UsbError::Stall)
    );
    d.control_out(request::SET_INLINE_MODE, 0, 0, &[], T)
        .unwrap();
    d.control_out(request::SET_RADIO_CHANNEL, 7, 0, &[], T)
        .unwrap();
    d.control_out(request::SET_RADIO_ADDRESS, 0, 0, &addr(1).0, T)
        .unwrap();
    d.control_out(request::SET_PACKET_LOSS_SIMULATION, 0, 0, &[100, 0], T)
        .unwrap();
    d.bulk_out(EP_OUT, &[0xFF], T).unwrap();
    assert_eq!(d.bulk_in(EP_IN, &mut buf, T), Ok(1));
    assert_eq!(buf[0], 0x00, "100 % packet loss");
    // Firmware scan: every channel, at most 32 results.
    let (mut d, air, _clock) = dongle(personality(Personality::CR2));
    for ch in 0..=60 {
        echo_at(&air, target(ch, DataRate::Rate2M, 0xE7));
    }
    d.control_out(request::CHANNEL_SCAN, 0, 60, &[0xFF], T)
        .unwrap();
    let n = d
        .control_in(request::CHANNEL_SCAN, 0, 0, &mut buf, T)
        .unwrap();
    assert_eq!(n, 32);
    assert_eq!(&buf[..3], &[0, 1, 2], "no 2M stride");
}

#[test]
fn a_peer_may_move_itself_while_receiving() {
    // The air is unlocked during `on_packet`: a Crazyflie told to change channel can move
    // without deadlocking the dongle.
    struct Hopper {
        air: Air,
        id: Option<streamline_radio::emulated::PeerId>,
        to: Target,
    }
    impl Peer for Hopper {
        fn on_packet(&mut self, _now: Timestamp, _p: &[u8], _b: bool) -> Option<AckReply> {
            if let Some(id) = self.id {
                assert!(self.air.move_peer(id, self.to));
            }
            Some(AckReply::empty())
        }
    }
    let (mut r, air, _clock) = radio(EmulatedConfig::default());
    let hopper = Arc::new(Mutex::new(Hopper {
        air: air.clone(),
        id: None,
        to: target(3, DataRate::Rate2M, 0xE7),
    }));
    let id = air.add_peer(target(2, DataRate::Rate2M, 0xE7), hopper.clone());
    hopper.lock().unwrap().id = Some(id);
    assert!(r.send_packet(&[0xFF]).unwrap().received);
    assert!(!r.send_packet(&[0xFF]).unwrap().received, "moved away");
    r.set_channel(3).unwrap();
    assert!(r.send_packet(&[0xFF]).unwrap().received);
    assert!(air.remove_peer(id));
    assert!(!air.remove_peer(id));
    assert_eq!(air.peer_count(), 0);
}
