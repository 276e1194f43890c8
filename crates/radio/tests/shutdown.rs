//! A radio thread's shutdown puts on the air everything asked for before it (every repeat of
//! every broadcast on every channel, the reliable queues), in bounded time, and reports what a
//! failed or hung dongle could not send.

#![allow(clippy::unwrap_used)] // test helpers panic on setup failure by design

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use streamline_core::Clock;
use streamline_crtp::link::LinkConfig;
use streamline_crtp::localization::LocalizationGeneric;
use streamline_crtp::pcap::{Direction, Medium, PcapRecord};
use streamline_crtp::{Command as _, Packet};
use streamline_radio::{
    Address, Air, ChannelCapture, Crazyradio, DataRate, EchoPeer, EmulatedConfig, EmulatedDongle,
    MonotonicClock, RadioThread, SHUTDOWN_FLUSH, SHUTDOWN_WAIT, SchedulerConfig, Target,
    UsbBackend, UsbError,
};

const CHANNELS: [u8; 2] = [80, 90];
const REPEATS: u8 = 5;

fn target(channel: u8, last: u8) -> Target {
    Target {
        channel,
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

fn stop() -> Packet {
    LocalizationGeneric::EmergencyStop.encode()
}

/// A USB backend that can be unplugged (every transfer then fails with `NoDevice`) or made to
/// hang (every transfer then blocks for `hang`).
struct Faulty<B> {
    inner: B,
    unplugged: Arc<AtomicBool>,
    hang: Arc<Mutex<Option<Duration>>>,
}

impl<B: UsbBackend> Faulty<B> {
    fn check(&self) -> Result<(), UsbError> {
        if let Some(d) = *self.hang.lock().unwrap() {
            std::thread::sleep(d);
            return Err(UsbError::Timeout);
        }
        if self.unplugged.load(Ordering::SeqCst) {
            return Err(UsbError::NoDevice);
        }
        Ok(())
    }
}

impl<B: UsbBackend> UsbBackend for Faulty<B> {
    fn control_out(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        self.check()?;
        self.inner.control_out(request, value, index, data, timeout)
    }

    fn control_in(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        self.check()?;
        self.inner.control_in(request, value, index, buf, timeout)
    }

    fn bulk_out(
        &mut self,
        endpoint: u8,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        self.check()?;
        self.inner.bulk_out(endpoint, data, timeout)
    }

    fn bulk_in(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        self.check()?;
        self.inner.bulk_in(endpoint, buf, timeout)
    }
}

struct Rig {
    thread: RadioThread,
    /// (channel, peer) of each Crazyflie, link id = index + 1
    peers: Vec<(u8, Arc<Mutex<EchoPeer>>)>,
    capture: crossbeam_channel::Receiver<PcapRecord>,
    unplugged: Arc<AtomicBool>,
    hang: Arc<Mutex<Option<Duration>>>,
}

/// One dongle (real transfer times, real clock) serving `per_channel` Crazyflies on each of
/// [`CHANNELS`]; `silent` ones hear but never ack.
fn rig(per_channel: u8, silent: bool) -> Rig {
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let air = Air::new();
    let mut peers = Vec::new();
    for &ch in &CHANNELS {
        for k in 0..per_channel {
            let (typed, shared) = EchoPeer::shared();
            typed.lock().unwrap().silent = silent;
            air.add_peer(target(ch, k + 1), shared);
            peers.push((ch, typed));
        }
    }
    let dongle = EmulatedDongle::new(EmulatedConfig::default(), clock.clone(), air);
    let info = dongle.device_info();
    let unplugged = Arc::new(AtomicBool::new(false));
    let hang = Arc::new(Mutex::new(None));
    let backend = Faulty {
        inner: dongle,
        unplugged: unplugged.clone(),
        hang: hang.clone(),
    };
    let radio = Crazyradio::new(backend, info).unwrap();
    let (tx, capture) = crossbeam_channel::bounded(1 << 16);
    let thread = RadioThread::spawn_with_capture(
        radio,
        SchedulerConfig::default(),
        clock,
        Some(Box::new(ChannelCapture::new(tx, 0))),
    )
    .unwrap();
    for (i, (ch, _)) in peers.iter().enumerate() {
        let last = (i % usize::from(per_channel)) as u8 + 1;
        thread
            .add_link(i as u32 + 1, target(*ch, last), plain())
            .unwrap();
    }
    Rig {
        thread,
        peers,
        capture,
        unplugged,
        hang,
    }
}

impl Rig {
    /// What the last tick of an interrupted flight asks for: the stop broadcast on every
    /// channel, then queued to every Crazyflie.
    fn emergency_stop(&self) {
        for &ch in &CHANNELS {
            self.thread
                .broadcast(ch, DataRate::Rate2M, vec![stop()], REPEATS)
                .unwrap();
        }
        for i in 0..self.peers.len() {
            self.thread.queue(i as u32 + 1, stop()).unwrap();
        }
    }
}

#[test]
fn a_stop_broadcast_just_before_shutdown_goes_out_every_repeat_on_every_channel() {
    // The bug was a race (the thread read the request to stop right after the broadcast and
    // left without stepping its scheduler): try it many times.
    for round in 0..20 {
        let r = rig(3, false);
        // Let the links come up, as in a flight.
        std::thread::sleep(Duration::from_millis(20));
        let before: Vec<usize> = r
            .peers
            .iter()
            .map(|(_, p)| p.lock().unwrap().log.len())
            .collect();
        r.emergency_stop();
        let started = Instant::now();
        let report = r.thread.shutdown();
        assert!(report.is_clean(), "round {round}: {report}");
        assert!(started.elapsed() < SHUTDOWN_WAIT, "round {round}");
        for (i, (ch, p)) in r.peers.iter().enumerate() {
            let p = p.lock().unwrap();
            let heard = p.log[before[i]..]
                .iter()
                .filter(|x| **x == stop().to_vec())
                .count();
            // Every repeat of its channel's broadcast, and the unicast copy (acked, once).
            assert_eq!(
                heard,
                usize::from(REPEATS) + 1,
                "round {round}: Crazyflie {i} on channel {ch}"
            );
        }
        let captured: Vec<PcapRecord> = r.capture.try_iter().collect();
        for &ch in &CHANNELS {
            let n = captured
                .iter()
                .filter(|x| {
                    x.direction == Direction::Uplink
                        && x.data == stop().to_vec()
                        && x.medium
                            == Medium::Radio {
                                address: Address::BROADCAST.0,
                                channel: ch,
                            }
                })
                .count();
            assert_eq!(n, usize::from(REPEATS), "round {round}: channel {ch}");
        }
    }
}

#[test]
fn reliable_packets_to_a_silent_crazyflie_are_reported_after_a_bounded_flush() {
    let r = rig(1, true);
    r.emergency_stop();
    let started = Instant::now();
    let report = r.thread.shutdown();
    let took = started.elapsed();
    // The broadcasts need no ack: they went out.
    assert_eq!(report.broadcasts_unsent, 0, "{report}");
    assert_eq!(report.reliable_unsent, [(1, 1), (2, 1)], "{report}");
    assert!(report.failure.is_none(), "{report}");
    assert!(
        took >= SHUTDOWN_FLUSH && took < SHUTDOWN_FLUSH + Duration::from_millis(500),
        "{took:?}"
    );
    assert!(
        report
            .to_string()
            .contains("2 queued packets to links 1, 2"),
        "{report}"
    );
}

#[test]
fn an_unplugged_dongle_is_reported_with_what_it_could_not_send() {
    // No links: nothing touches USB until the shutdown's flush.
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let dongle = EmulatedDongle::new(EmulatedConfig::default(), clock.clone(), Air::new());
    let info = dongle.device_info();
    let unplugged = Arc::new(AtomicBool::new(false));
    let backend = Faulty {
        inner: dongle,
        unplugged: unplugged.clone(),
        hang: Arc::default(),
    };
    let radio = Crazyradio::new(backend, info).unwrap();
    // A tick far away: the broadcasts wait for the shutdown.
    let config = SchedulerConfig {
        tick: Duration::from_secs(60),
        ..SchedulerConfig::default()
    };
    let thread = RadioThread::spawn(radio, config, clock).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    unplugged.store(true, Ordering::SeqCst);
    for &ch in &CHANNELS {
        thread
            .broadcast(ch, DataRate::Rate2M, vec![stop()], REPEATS)
            .unwrap();
    }
    let started = Instant::now();
    let report = thread.shutdown();
    assert!(started.elapsed() < SHUTDOWN_WAIT);
    assert_eq!(report.broadcasts_unsent, 2 * u64::from(REPEATS), "{report}");
    let why = report.failure.clone().unwrap();
    assert!(why.contains("Crazyradio disconnected"), "{why}");
    assert!(
        report.to_string().contains("10 broadcast packets not sent"),
        "{report}"
    );
}

#[test]
fn a_dongle_that_dies_mid_flight_reports_at_shutdown() {
    let r = rig(1, false);
    std::thread::sleep(Duration::from_millis(20));
    // Polls fail at once: the thread stops on its own.
    r.unplugged.store(true, Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(50));
    let started = Instant::now();
    let report = r.thread.shutdown();
    assert!(started.elapsed() < SHUTDOWN_WAIT);
    assert!(
        report
            .failure
            .as_deref()
            .is_some_and(|f| f.contains("Crazyradio disconnected")),
        "{report}"
    );
}

#[test]
fn a_hung_dongle_does_not_hold_the_shutdown_past_its_bound() {
    let r = rig(1, false);
    std::thread::sleep(Duration::from_millis(20));
    *r.hang.lock().unwrap() = Some(SHUTDOWN_WAIT + Duration::from_secs(1));
    r.emergency_stop();
    let started = Instant::now();
    let report = r.thread.shutdown();
    let took = started.elapsed();
    assert!(
        took < SHUTDOWN_WAIT + Duration::from_millis(300),
        "{took:?}"
    );
    assert!(
        report
            .failure
            .as_deref()
            .is_some_and(|f| f.contains("did not stop within")),
        "{report}"
    );
}
