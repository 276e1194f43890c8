//! Host overhead per packet of the radio stack over the emulated dongle with zero transfer
//! time: what the CPU spends per packet in scheduler, link state machine, driver and emulated
//! firmware (synchronous), and the same through the radio thread and its channels. The
//! target is under 5 us per packet, so the radio (about 1 ms per packet on a PA), never the
//! host, bounds the packet rate.

#![allow(clippy::unwrap_used)]

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use streamline_core::{Clock, Timestamp, VirtualClock};
use streamline_crtp::Command;
use streamline_crtp::link::LinkConfig;
use streamline_crtp::setpoint::GenericSetpoint;
use streamline_radio::{
    AckReply, Address, Air, Crazyradio, DataRate, EmulatedConfig, EmulatedDongle, MonotonicClock,
    Peer, RadioScheduler, RadioThread, SchedulerConfig, Target, Timing,
};

/// A Crazyflie stand-in that acks everything with an empty payload; counts unicast packets
/// in `.0` and setpoints in `.1`.
struct Counter(Arc<AtomicU64>, Arc<AtomicU64>);

impl Peer for Counter {
    fn on_packet(&mut self, _: Timestamp, payload: &[u8], broadcast: bool) -> Option<AckReply> {
        if broadcast {
            return None;
        }
        self.0.fetch_add(1, Ordering::Relaxed);
        if payload.first().map(|h| h & 0xF3) == Some(0x70) {
            self.1.fetch_add(1, Ordering::Relaxed);
        }
        Some(AckReply::new(&[0xF3]))
    }
}

fn target(i: u32) -> Target {
    Target {
        channel: 80,
        rate: DataRate::Rate2M,
        address: Address::from_u64(0xE7E7E7E700 | u64::from(i)),
    }
}

type Counts = (Arc<AtomicU64>, Arc<AtomicU64>);

fn dongle(n: u32, clock: Arc<dyn Clock>) -> (Crazyradio<EmulatedDongle>, Counts) {
    let air = Air::new();
    let packets = Arc::new(AtomicU64::new(0));
    let setpoints = Arc::new(AtomicU64::new(0));
    for i in 1..=n {
        let c = Counter(packets.clone(), setpoints.clone());
        air.add_peer(target(i), Arc::new(Mutex::new(c)));
    }
    let d = EmulatedDongle::new(
        EmulatedConfig {
            timing: Timing::ZERO,
            record_transfers: false,
            ..EmulatedConfig::default()
        },
        clock,
        air,
    );
    let info = d.device_info();
    (Crazyradio::new(d, info).unwrap(), (packets, setpoints))
}

fn link_config() -> LinkConfig {
    LinkConfig {
        safelink: false,
        ..LinkConfig::default()
    }
}

fn bench(c: &mut Criterion) {
    let sp = GenericSetpoint::position(1.0, 2.0, 1.0, 0.0).encode();
    let mut g = c.benchmark_group("radio_host_per_packet");
    for n in [1u32, 50] {
        // Synchronous: one tick's setpoints for n Crazyflies through RadioScheduler::step.
        let clock = Arc::new(VirtualClock::new());
        let (radio, (packets, setpoints)) = dongle(n, clock.clone());
        let mut s = RadioScheduler::new(radio, SchedulerConfig::default(), clock.now());
        for i in 1..=n {
            s.add_link(i, target(i), link_config(), clock.now())
                .unwrap();
        }
        let mut events = Vec::new();
        g.bench_with_input(BenchmarkId::new("scheduler", n), &n, |b, &n| {
            b.iter_custom(|iters| {
                let sent_before = packets.load(Ordering::Relaxed);
                let start = Instant::now();
                for _ in 0..iters {
                    clock.advance(Duration::from_millis(10));
                    for i in 1..=n {
                        s.set_setpoint(i, sp).unwrap();
                    }
                    let before = setpoints.load(Ordering::Relaxed);
                    while setpoints.load(Ordering::Relaxed) < before + u64::from(n) {
                        s.step(&*clock, &mut events).unwrap();
                    }
                    events.clear();
                }
                // Per packet on the air (setpoints and the polls between them), so `iters`
                // is scaled by the packets each iteration really sent.
                let sent = (packets.load(Ordering::Relaxed) - sent_before).max(1);
                start.elapsed().mul_f64(iters as f64 / sent as f64)
            })
        });

        // Through the radio thread, kept saturated: the producer refreshes every Crazyflie's
        // latest-wins slot while the thread drains them, so the figure is the thread's cost
        // per packet (slot hand-over included), not the latency of waking a sleeping thread.
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
        let (radio, (packets, _)) = dongle(n, clock.clone());
        let thread = RadioThread::spawn(radio, SchedulerConfig::default(), clock).unwrap();
        for i in 1..=n {
            thread.add_link(i, target(i), link_config()).unwrap();
        }
        const BATCH: u64 = 1000;
        g.bench_with_input(BenchmarkId::new("thread", n), &n, |b, &n| {
            b.iter_custom(|iters| {
                let start = Instant::now();
                let goal = packets.load(Ordering::Relaxed) + iters * BATCH;
                while packets.load(Ordering::Relaxed) < goal {
                    for i in 1..=n {
                        thread.set_setpoint(i, sp);
                    }
                    while thread.events().try_recv().is_ok() {}
                }
                start.elapsed() / BATCH as u32
            })
        });
        thread.shutdown();
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
