//! One 100 Hz tick's CRTP work for 50 Crazyflies: 50 full-state setpoints and the packed
//! external positions of all 50 (13 broadcast packets), encoded by the station and decoded by
//! the simulator; plus the link state machine's per-packet bookkeeping.

#![allow(clippy::unwrap_used)]

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use streamline_core::Timestamp;
use streamline_crtp::Command;
use streamline_crtp::link::{AckInfo, Link, LinkConfig};
use streamline_crtp::localization::{PackedPositions, position_packets};
use streamline_crtp::setpoint::{FullState, GenericSetpoint};

const N: usize = 50;

fn states() -> Vec<FullState> {
    (0..N)
        .map(|i| {
            let a = i as f32 * 0.1;
            FullState {
                position: [a.cos() * 2.0, a.sin() * 2.0, 1.0],
                velocity: [-a.sin() * 0.3, a.cos() * 0.3, 0.0],
                acceleration: [0.01, -0.02, 0.0],
                orientation: [0.0, 0.0, (a / 2.0).sin(), (a / 2.0).cos()],
                angular_rate: [0.0, 0.0, 0.1],
            }
        })
        .collect()
}

fn positions() -> Vec<(u8, [f32; 3])> {
    states()
        .iter()
        .enumerate()
        .map(|(i, s)| (i as u8 + 1, s.position))
        .collect()
}

fn bench(c: &mut Criterion) {
    let states = states();
    let positions = positions();
    let mut g = c.benchmark_group("crtp_tick_50cf");
    g.bench_function("encode", |b| {
        b.iter(|| {
            let mut n = 0;
            for s in &states {
                let p = GenericSetpoint::full_state(*black_box(s)).encode();
                n += p.data_len();
            }
            let packed = position_packets(black_box(positions.iter().copied()));
            n + packed.len()
        })
    });
    let setpoints: Vec<_> = states
        .iter()
        .map(|s| GenericSetpoint::full_state(*s).encode())
        .collect();
    let packed = position_packets(positions.iter().copied());
    assert_eq!(packed.len(), N.div_ceil(4));
    g.bench_function("decode", |b| {
        b.iter(|| {
            let mut n = 0;
            for p in &setpoints {
                if let GenericSetpoint::FullState(..) =
                    GenericSetpoint::decode(black_box(p)).unwrap()
                {
                    n += 1;
                }
            }
            for p in &packed {
                n += PackedPositions::decode(black_box(p)).unwrap().items().len();
            }
            n
        })
    });
    g.finish();

    // The link state machine's share of each unicast packet: poll, then the ack.
    let mut link = Link::new(LinkConfig::default(), Timestamp::ZERO);
    let mut t = Timestamp::ZERO;
    // Finish the safelink handshake first.
    while let Some(p) = link.poll_background(t) {
        if p.data() == [0x05, 0x01] {
            link.on_ack(t, &AckInfo::new(&[0xFF, 0x05, 0x01]));
            break;
        }
        link.on_ack(t, &AckInfo::new(&[0xF3]));
    }
    let sp = setpoints[0];
    c.bench_function("link_setpoint_round_trip", |b| {
        b.iter(|| {
            t += Duration::from_micros(100);
            link.set_setpoint(black_box(sp));
            let p = link.poll_setpoint(t).unwrap();
            black_box(link.on_ack(t, &AckInfo::new(&[0xF3])));
            p
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
