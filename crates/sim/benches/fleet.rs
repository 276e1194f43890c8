//! Simulated seconds per wall second for 1, 10 and 100 Crazyflies, each receiving 100 Hz
//! position setpoints and 100 Hz packed-position broadcasts (4 Crazyflies per packet, every
//! packet heard by every Crazyflie), with 1 kHz dynamics.
//!
//! Packets are delivered directly through each Crazyflie's radio entry point
//! ([`SimCrazyflie::receive_radio`], the [`streamline_radio::Peer`] the emulated air calls),
//! so the nRF link layer, CRTP decoding, commander and estimator all run, but no dongle or
//! scheduler does: this measures the simulator alone. One iteration is one simulated second;
//! the speed-up is 1 s divided by the reported time (printed once before criterion runs).
//! Target: 100 Crazyflies at 20x real time or better on one core.
//!
//! A second group, `dry_run_stack`, runs the same traffic through the whole dry-run stack:
//! the radio scheduler (safelink links, latest-wins setpoints, broadcasts, null-packet polling)
//! driving the real Crazyradio driver over the emulated dongle, whose transfers take zero time
//! (`Timing::ZERO`), on a virtual clock; it measures driver, scheduler and simulator together.

#![allow(clippy::unwrap_used, missing_docs)]

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use std::sync::Arc;

use streamline_core::{Clock, Timestamp, VirtualClock};
use streamline_crtp::Command;
use streamline_crtp::hl::HlCommand;
use streamline_crtp::link::LinkConfig;
use streamline_crtp::localization::position_packets;
use streamline_crtp::setpoint::GenericSetpoint;
use streamline_radio::{
    Air, Crazyradio, EmulatedConfig, EmulatedDongle, RadioScheduler, SchedulerConfig, Timing,
};
use streamline_sim::fleet::lock;
use streamline_sim::{Fleet, FleetConfig};

struct Rig {
    fleet: Fleet,
    now: Timestamp,
}

fn rig(n: usize) -> Rig {
    let fleet = Fleet::new(
        FleetConfig {
            count: n,
            ..FleetConfig::default()
        },
        Timestamp::ZERO,
    );
    // Airborne first, so the benchmark flies rather than sits on the ground.
    let takeoff = HlCommand::takeoff(1.0, 1.0, 0, None).encode().to_vec();
    for a in fleet.agents() {
        lock(a).receive_radio(Timestamp::ZERO, &takeoff, false);
    }
    fleet.advance_to(Timestamp::from_millis(2000));
    Rig {
        fleet,
        now: Timestamp::from_millis(2000),
    }
}

/// One simulated second: 100 ticks of setpoints and broadcasts, dynamics in between.
fn second(r: &mut Rig) {
    let n = r.fleet.len();
    for tick in 0..100u32 {
        let t = r.now;
        let phase = f64::from(tick) * 0.01;
        let positions: Vec<(u8, [f32; 3])> = (0..n)
            .map(|k| {
                let p = lock(&r.fleet.agents()[k]).body().pos;
                (k as u8 + 1, [p[0] as f32, p[1] as f32, p[2] as f32])
            })
            .collect();
        let broadcasts: Vec<Vec<u8>> = position_packets(positions)
            .iter()
            .map(|p| p.to_vec())
            .collect();
        for (k, a) in r.fleet.agents().iter().enumerate() {
            let start = r.fleet.config().start_pos(k);
            let sp = GenericSetpoint::position(
                start[0] as f32 + (phase as f32).sin() * 0.2,
                start[1] as f32,
                1.0,
                0.0,
            )
            .encode()
            .to_vec();
            let mut a = lock(a);
            for b in &broadcasts {
                a.receive_radio(t, b, true);
            }
            black_box(a.receive_radio(t, &sp, false));
        }
        r.now += Duration::from_millis(10);
        r.fleet.advance_to(r.now);
    }
}

struct Stack {
    fleet: Fleet,
    clock: Arc<VirtualClock>,
    sched: RadioScheduler<EmulatedDongle>,
    events: Vec<streamline_radio::RadioEvent>,
}

fn stack(n: usize) -> Stack {
    let clock = Arc::new(VirtualClock::new());
    let fleet = Fleet::new(
        FleetConfig {
            count: n,
            ..FleetConfig::default()
        },
        clock.now(),
    );
    let air = Air::new();
    fleet.attach(&air);
    let dongle = EmulatedDongle::new(
        EmulatedConfig {
            timing: Timing::ZERO,
            record_transfers: false,
            ..EmulatedConfig::default()
        },
        clock.clone(),
        air,
    );
    let info = dongle.device_info();
    let radio = Crazyradio::new(dongle, info).unwrap();
    let mut sched = RadioScheduler::new(radio, SchedulerConfig::default(), clock.now());
    for k in 0..n {
        sched
            .add_link(
                k as u32,
                fleet.target(k),
                LinkConfig::default(),
                clock.now(),
            )
            .unwrap();
        sched
            .queue(k as u32, HlCommand::takeoff(1.0, 1.0, 0, None).encode())
            .unwrap();
    }
    let mut s = Stack {
        fleet,
        clock,
        sched,
        events: Vec::new(),
    };
    run_stack(&mut s, Timestamp::from_millis(2000));
    // The takeoff went through the scheduler: every Crazyflie is airborne before measuring.
    for a in s.fleet.agents() {
        let z = lock(a).body().pos[2];
        assert!(z > 0.8, "not airborne through the stack: z = {z}");
    }
    s
}

fn run_stack(s: &mut Stack, until: Timestamp) {
    while s.clock.now() < until {
        let wake = s.sched.step(&*s.clock, &mut s.events).unwrap();
        if wake > s.clock.now() {
            s.clock.advance_to(wake.min(until));
        }
        s.fleet.advance_to(s.clock.now());
    }
    s.events.clear();
}

/// One simulated second through scheduler, driver and emulated dongle.
fn stack_second(s: &mut Stack) {
    let n = s.fleet.len();
    let rate = s.fleet.config().rate;
    for tick in 0..100u32 {
        let phase = f64::from(tick) * 0.01;
        let positions: Vec<(u8, [f32; 3])> = (0..n)
            .map(|k| {
                let p = lock(&s.fleet.agents()[k]).body().pos;
                (k as u8 + 1, [p[0] as f32, p[1] as f32, p[2] as f32])
            })
            .collect();
        s.sched.broadcast(80, rate, position_packets(positions), 1);
        for k in 0..n {
            let start = s.fleet.config().start_pos(k);
            let sp = GenericSetpoint::position(
                start[0] as f32 + (phase as f32).sin() * 0.2,
                start[1] as f32,
                1.0,
                0.0,
            );
            s.sched.set_setpoint(k as u32, sp.encode()).unwrap();
        }
        let until = s.clock.now() + Duration::from_millis(10);
        run_stack(s, until);
    }
    black_box(s.sched.counters());
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("fleet_sim_second");
    g.sample_size(10);
    for n in [1usize, 10, 100] {
        let mut r = rig(n);
        let t = Instant::now();
        second(&mut r);
        let wall = t.elapsed().as_secs_f64();
        println!(
            "fleet of {n}: {:.1}x real time (one simulated second in {:.1} ms)",
            1.0 / wall,
            wall * 1e3
        );
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| second(&mut r));
        });
    }
    g.finish();
    let mut g = c.benchmark_group("dry_run_stack");
    g.sample_size(10);
    for n in [1usize, 10, 100] {
        let mut s = stack(n);
        let t = Instant::now();
        stack_second(&mut s);
        let wall = t.elapsed().as_secs_f64();
        println!(
            "dry-run stack with {n}: {:.1}x real time (one simulated second in {:.1} ms)",
            1.0 / wall,
            wall * 1e3
        );
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| stack_second(&mut s));
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
