//! The radio scheduler and thread against the emulated dongle: tick order, latest-wins
//! setpoints, reliable delivery, broadcasts, link loss, and the thread's plumbing.

#![allow(clippy::unwrap_used)] // test helpers panic on setup failure by design

use std::sync::{Arc, Mutex};
use std::time::Duration;

use streamline_core::{Clock, Timestamp, VirtualClock};
use streamline_crtp::Packet;
use streamline_crtp::link::{LinkConfig, LinkEvent};
use streamline_radio::emulated::TransferKind;
use streamline_radio::{
    Address, Air, Crazyradio, DataRate, EchoPeer, EmulatedConfig, EmulatedDongle, MonotonicClock,
    RadioEvent, RadioScheduler, RadioThread, SchedulerConfig, Target, ThreadEvent, Timing,
};

fn target(last: u8) -> Target {
    Target {
        channel: 80,
        rate: DataRate::Rate2M,
        address: Address([0xE7, 0xE7, 0xE7, 0xE7, last]),
    }
}

fn plain() -> LinkConfig {
    LinkConfig {
        safelink: false,
        ..LinkConfig::default()
    }
}

struct Rig {
    clock: Arc<VirtualClock>,
    sched: RadioScheduler<EmulatedDongle>,
    peers: Vec<Arc<Mutex<EchoPeer>>>,
}

fn rig(n: u8, timing: Timing, config: LinkConfig) -> Rig {
    let clock = Arc::new(VirtualClock::new());
    let air = Air::new();
    let mut peers = Vec::new();
    for i in 1..=n {
        let (typed, shared) = EchoPeer::shared();
        air.add_peer(target(i), shared);
        peers.push(typed);
    }
    let dongle = EmulatedDongle::new(
        EmulatedConfig {
            timing,
            ..EmulatedConfig::default()
        },
        clock.clone(),
        air,
    );
    let info = dongle.device_info();
    let radio = Crazyradio::new(dongle, info).unwrap();
    let mut sched = RadioScheduler::new(radio, SchedulerConfig::default(), clock.now());
    for i in 1..=n {
        sched
            .add_link(u32::from(i), target(i), config.clone(), clock.now())
            .unwrap();
    }
    Rig {
        clock,
        sched,
        peers,
    }
}

impl Rig {
    /// Step until virtual time `until`, sleeping to each wake-up the scheduler asks for.
    fn run_until(&mut self, until: Timestamp) -> Vec<RadioEvent> {
        let mut events = Vec::new();
        while self.clock.now() < until {
            let wake = self.sched.step(&*self.clock, &mut events).unwrap();
            if wake > self.clock.now() {
                self.clock.advance_to(wake.min(until));
            }
        }
        events
    }

    fn peer_log(&self, i: usize) -> Vec<Vec<u8>> {
        self.peers[i].lock().unwrap().log.clone()
    }
}

fn setpoint(x: f32) -> Packet {
    use streamline_crtp::Command;
    streamline_crtp::setpoint::GenericSetpoint::position(x, 0.0, 1.0, 0.0).encode()
}

fn echo(tag: u8) -> Packet {
    Packet::new(15, 0, &[tag, 1, 2, 3]).unwrap()
}

#[test]
fn latest_setpoint_wins_and_stale_ones_are_never_sent() {
    let mut r = rig(1, Timing::default(), plain());
    r.sched.set_setpoint(1, setpoint(1.0)).unwrap();
    r.sched.set_setpoint(1, setpoint(2.0)).unwrap();
    r.sched.set_setpoint(1, setpoint(3.0)).unwrap();
    r.run_until(Timestamp::from_millis(30));
    let sent: Vec<Vec<u8>> = r
        .peer_log(0)
        .into_iter()
        .filter(|p| p.first() == Some(&0x7C))
        .collect();
    assert_eq!(
        sent,
        vec![setpoint(3.0).to_vec()],
        "only the newest setpoint goes out"
    );
    assert_eq!(r.sched.counters().setpoints_dropped, 2);
    assert_eq!(r.sched.counters().setpoints, 1);
}

#[test]
fn each_tick_sends_broadcasts_then_setpoints_then_background() {
    let mut r = rig(3, Timing::default(), plain());
    // Let the links settle into idle polling first.
    r.run_until(Timestamp::from_millis(200));
    r.sched.radio_mut().backend_mut().take_transfer_log();
    for id in 1..=3 {
        r.sched.queue(id, echo(id as u8)).unwrap();
        r.sched
            .set_setpoint(id, setpoint(f32::from(id as u8)))
            .unwrap();
    }
    let packed = Packet::new(6, 2, &[1, 0, 0, 0, 0, 0, 0]).unwrap();
    r.sched
        .broadcast(80, DataRate::Rate2M, vec![packed, packed], 2);
    r.run_until(Timestamp::from_millis(220));
    let outs: Vec<Vec<u8>> = r
        .sched
        .radio_mut()
        .backend_mut()
        .take_transfer_log()
        .into_iter()
        .filter(|t| t.kind == TransferKind::BulkOut)
        .map(|t| t.data)
        .collect();
    let first_setpoint = outs.iter().position(|d| d[0] == 0x7C).unwrap();
    let last_broadcast = outs.iter().rposition(|d| d[0] == 0x6E).unwrap();
    let first_echo = outs.iter().position(|d| d[0] & 0xF3 == 0xF0).unwrap();
    assert!(
        last_broadcast < first_setpoint,
        "broadcasts first: {outs:02x?}"
    );
    assert!(
        first_setpoint < first_echo,
        "setpoints before background: {outs:02x?}"
    );
    // Two repeats of the two packets; 8-byte packets are too short for the firmware's
    // two-halves split, so each is its own transfer.
    assert_eq!(outs.iter().filter(|d| d[0] == 0x6E).count(), 4);
    for i in 0..3 {
        assert_eq!(r.peers[i].lock().unwrap().broadcasts, 4);
    }
}

#[test]
fn long_broadcast_pairs_share_one_usb_transfer() {
    let mut r = rig(1, Timing::default(), plain());
    r.sched.radio_mut().backend_mut().take_transfer_log();
    let full = Packet::new(6, 2, &[7u8; 28]).unwrap();
    r.sched
        .broadcast(80, DataRate::Rate2M, vec![full, full, full], 1);
    let events = r.run_until(r.clock.now() + Duration::from_millis(5));
    assert!(
        !events
            .iter()
            .any(|e| matches!(e, RadioEvent::TransferError { .. })),
        "{events:?}"
    );
    let outs: Vec<usize> = r
        .sched
        .radio_mut()
        .backend_mut()
        .take_transfer_log()
        .into_iter()
        .filter(|t| t.kind == TransferKind::BulkOut && t.data[0] == 0x6E)
        .map(|t| t.data.len())
        .collect();
    assert_eq!(
        outs,
        vec![58, 29],
        "a pair in one transfer, the odd one alone"
    );
    assert_eq!(r.peers[0].lock().unwrap().broadcasts, 3);
    let c = r.sched.counters();
    assert_eq!((c.broadcast, c.broadcast_transfers), (3, 2));
}

#[test]
fn reliable_packets_arrive_and_their_answers_come_back() {
    let mut r = rig(2, Timing::default(), LinkConfig::default());
    for tag in 0..10u8 {
        r.sched.queue(1 + u32::from(tag % 2), echo(tag)).unwrap();
    }
    let events = r.run_until(Timestamp::from_millis(500));
    let mut tags: Vec<(u32, u8)> = events
        .iter()
        .filter_map(|e| match e {
            RadioEvent::Downlink { id, packet, .. } if packet.port() == 15 => {
                Some((*id, packet.data()[0]))
            }
            _ => None,
        })
        .collect();
    tags.sort();
    let want: Vec<(u32, u8)> = (0..10u8).map(|t| (1 + u32::from(t % 2), t)).collect();
    let mut want = want;
    want.sort();
    assert_eq!(tags, want, "every echo answered exactly once");
    assert!(events.iter().any(|e| matches!(
        e,
        RadioEvent::Link {
            event: LinkEvent::SafelinkEnabled,
            ..
        }
    )));
}

#[test]
fn a_silent_crazyflie_is_reported_lost_and_others_keep_flowing() {
    let mut r = rig(2, Timing::default(), plain());
    r.run_until(Timestamp::from_millis(100));
    r.peers[0].lock().unwrap().silent = true;
    let mut lost_at = None;
    let mut delivered_to_2 = 0;
    for ms in (110..=2000).step_by(10) {
        r.sched.set_setpoint(1, setpoint(0.5)).unwrap();
        r.sched.set_setpoint(2, setpoint(0.5)).unwrap();
        r.sched.queue(2, echo(ms as u8)).ok();
        for e in r.run_until(Timestamp::from_millis(ms)) {
            match e {
                RadioEvent::Link {
                    id: 1,
                    event: LinkEvent::Lost { detected_at, .. },
                } => lost_at = Some(detected_at),
                RadioEvent::Link {
                    id: 2,
                    event: LinkEvent::Lost { .. },
                } => {
                    panic!("the healthy link was declared lost")
                }
                RadioEvent::Downlink { id: 2, .. } => delivered_to_2 += 1,
                _ => {}
            }
        }
    }
    let lost_at = lost_at.expect("link 1 lost");
    let silent_for = lost_at.saturating_since(Timestamp::from_millis(100));
    assert!(
        silent_for >= Duration::from_millis(1000) && silent_for < Duration::from_millis(1100),
        "lost after the configured 1 s of silence, got {silent_for:?}"
    );
    assert!(
        delivered_to_2 > 100,
        "link 2 kept its traffic: {delivered_to_2}"
    );
    assert!(matches!(
        r.sched.link(1).unwrap().state(),
        streamline_crtp::link::LinkState::Lost { .. }
    ));
}

#[test]
fn stats_are_emitted_every_period() {
    let mut r = rig(2, Timing::default(), plain());
    let events = r.run_until(Timestamp::from_millis(3050));
    let stats: Vec<(u32, Timestamp)> = events
        .iter()
        .filter_map(|e| match e {
            RadioEvent::Stats { id, at, stats } => {
                assert_eq!(stats.ack_rate, Some(1.0), "echo peers ack everything");
                Some((*id, *at))
            }
            _ => None,
        })
        .collect();
    assert_eq!(stats.len(), 6, "two links, three periods: {stats:?}");
    assert!(
        events
            .iter()
            .any(|e| matches!(e, RadioEvent::Dongle { counters, .. } if counters.polls > 0))
    );
}

#[test]
fn zero_time_dongle_runs_deterministically() {
    let run = || {
        let mut r = rig(3, Timing::ZERO, LinkConfig::default());
        let mut log = Vec::new();
        for ms in (0..300).step_by(10) {
            for id in 1..=3 {
                r.sched
                    .set_setpoint(id, setpoint(ms as f32 * 0.01))
                    .unwrap();
            }
            r.sched.queue(1, echo(ms as u8)).ok();
            log.extend(r.run_until(Timestamp::from_millis(ms + 10)));
        }
        (format!("{log:?}"), r.sched.counters())
    };
    assert_eq!(run(), run());
}

#[test]
fn the_thread_carries_setpoints_and_answers_and_shuts_down() {
    let air = Air::new();
    let (peer, shared) = EchoPeer::shared();
    air.add_peer(target(1), shared);
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let dongle = EmulatedDongle::new(
        EmulatedConfig {
            timing: Timing::ZERO,
            ..EmulatedConfig::default()
        },
        clock.clone(),
        air,
    );
    let info = dongle.device_info();
    let radio = Crazyradio::new(dongle, info).unwrap();
    let thread = RadioThread::spawn(radio, SchedulerConfig::default(), clock).unwrap();
    thread.add_link(1, target(1), plain()).unwrap();
    // Unknown links are refused through the event channel, not by blocking.
    thread.queue(9, echo(9)).unwrap();
    thread.set_setpoint(1, setpoint(0.25));
    thread.queue(1, echo(42)).unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    let (mut echoed, mut refused) = (false, false);
    while !(echoed && refused) && std::time::Instant::now() < deadline {
        match thread.events().recv_timeout(Duration::from_millis(100)) {
            Ok(ThreadEvent::Radio(RadioEvent::Downlink { id: 1, packet, .. })) => {
                echoed |= packet.data() == echo(42).data();
            }
            Ok(ThreadEvent::Refused(_)) => refused = true,
            _ => {}
        }
    }
    assert!(echoed && refused, "echoed {echoed}, refused {refused}");
    assert!(
        peer.lock()
            .unwrap()
            .log
            .iter()
            .any(|p| *p == setpoint(0.25).to_vec()),
        "setpoint reached the Crazyflie"
    );
    let started = std::time::Instant::now();
    thread.shutdown();
    assert!(
        started.elapsed() < Duration::from_secs(1),
        "shutdown is prompt"
    );
}

#[test]
fn crazyradio_2_runs_in_inline_mode_with_rssi() {
    use streamline_radio::{InlineMode, Personality};
    let clock = Arc::new(VirtualClock::new());
    let air = Air::new();
    for i in 1..=2 {
        air.add_peer(target(i), EchoPeer::shared().1);
    }
    let dongle = EmulatedDongle::new(
        EmulatedConfig {
            personality: Personality::CR2,
            ..EmulatedConfig::default()
        },
        clock.clone(),
        air,
    );
    let info = dongle.device_info();
    let radio = Crazyradio::new(dongle, info).unwrap();
    let mut sched = RadioScheduler::new(radio, SchedulerConfig::default(), clock.now());
    assert_eq!(sched.radio().inline_mode(), InlineMode::OnWithRssi);
    for i in 1..=2u8 {
        sched
            .add_link(u32::from(i), target(i), plain(), clock.now())
            .unwrap();
    }
    sched.radio_mut().backend_mut().take_transfer_log();
    let mut events = Vec::new();
    let until = clock.now() + Duration::from_millis(1100);
    while clock.now() < until {
        for i in 1..=2 {
            sched.set_setpoint(i, setpoint(0.1)).unwrap();
        }
        let wake = sched.step(&*clock, &mut events).unwrap();
        clock.advance_to(wake.max(clock.now() + Duration::from_micros(100)));
    }
    let controls = sched
        .radio_mut()
        .backend_mut()
        .take_transfer_log()
        .iter()
        .filter(|t| t.kind == TransferKind::ControlOut)
        .count();
    assert_eq!(controls, 0, "switching Crazyflies costs no control request");
    let rssi = events.iter().find_map(|e| match e {
        RadioEvent::Stats { stats, .. } => stats.rssi_last_dbm,
        _ => None,
    });
    assert_eq!(
        rssi,
        Some(-40),
        "RSSI of the emulated ack reaches the statistics"
    );
}

#[test]
fn the_capture_sink_sees_every_packet_both_ways_and_decodes() {
    use streamline_crtp::pcap::{Direction, Medium, PcapReader, PcapWriter};
    use streamline_radio::scheduler::ChannelCapture;
    let mut r = rig(1, Timing::default(), plain());
    let (tx, rx) = crossbeam_channel::bounded(10_000);
    r.sched.set_capture(Box::new(ChannelCapture::new(tx, 0)));
    r.sched.queue(1, echo(5)).unwrap();
    r.sched.set_setpoint(1, setpoint(0.5)).unwrap();
    let packed = Packet::new(6, 2, &[1, 0, 0, 0, 0, 0, 0]).unwrap();
    r.sched.broadcast(80, DataRate::Rate2M, vec![packed], 3);
    let until = r.clock.now() + Duration::from_millis(50);
    r.run_until(until);
    let records: Vec<_> = rx.try_iter().collect();
    let ups = records
        .iter()
        .filter(|x| x.direction == Direction::Uplink)
        .count();
    // The peer logs broadcasts too.
    let sent = r.peer_log(0).len();
    assert_eq!(ups, sent, "every uplink packet heard, broadcasts included");
    assert_eq!(
        records
            .iter()
            .filter(|x| matches!(x.medium, Medium::Radio { address, .. } if address == Address::BROADCAST.0))
            .count(),
        3
    );
    let echo_back = records
        .iter()
        .find(|x| x.direction == Direction::Downlink && x.data[1..] == echo(5).data()[..])
        .expect("the echo answer is captured");
    assert_eq!(echo_back.data[0] & 0xF3, 0xF0);
    // Through the PCAP writer and back.
    let mut w = PcapWriter::new(Vec::new(), Duration::from_secs(1_700_000_000)).unwrap();
    for x in &records {
        w.write(x).unwrap();
    }
    let bytes = w.into_inner();
    let back: Vec<_> = PcapReader::with_epoch(&bytes[..], Duration::from_secs(1_700_000_000))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(back.len(), records.len());
    assert_eq!(back[0].data, records[0].data);
}
