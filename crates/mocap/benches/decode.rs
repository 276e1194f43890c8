//! Benchmarks of the NatNet path.
//!
//! * `natnet_decode/*`: decoding one FRAMEOFDATA with 50 rigid bodies (bitstream 3.0 and 4.1,
//!   frames from the independent `natnet` crate encoder), and decode + naming + publish into a
//!   `PoseTable` (what the client does per datagram).
//! * `natnet_loopback_latency`: end to end on 127.0.0.1, from handing a datagram to the kernel
//!   until the pose is readable from the source the loop holds; the client runs on a tokio
//!   runtime as in the station. Percentiles over 2000 frames are printed to stderr.

// A benchmark's setup panics on failure like a test.
#![allow(clippy::unwrap_used)]

use std::hint::black_box;
use std::net::UdpSocket as StdUdp;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ::natnet as oracle;
use criterion::{Criterion, criterion_group, criterion_main};
use streamline_core::pose::{PoseSource, PoseTable};
use streamline_core::{FrameTransform, Timestamp};
use streamline_mocap::client::StdClock;
use streamline_mocap::client::natnet::{NatNetConfig, spawn};
use streamline_mocap::natnet::{self, Version};

const BODIES: i32 = 50;

fn frame_datagram(v: oracle::Version, number: i32) -> Vec<u8> {
    let server = oracle::SyntheticServer::new(v, 10_000_000);
    let bodies: Vec<_> = (0..BODIES)
        .map(|i| {
            oracle::PlannedBody::tracked(
                i,
                [i as f32 * 0.1, 0.5, 1.0],
                [0.0, 0.0, 0.38268343, 0.9238795],
            )
        })
        .collect();
    server
        .datagram(number, f64::from(number) / 120.0, &bodies)
        .unwrap()
}

fn modeldef_datagram(v: oracle::Version) -> Vec<u8> {
    let datasets = (0..BODIES)
        .map(|i| {
            oracle::DataSet::RigidBody(oracle::RigidBodyDef {
                name: format!("cf{i}"),
                id: i,
                parent_id: -1,
                offset: [0.0; 3],
                tail: 0i32.to_le_bytes().to_vec(),
            })
        })
        .collect();
    oracle::ModelDef { datasets }.to_datagram(v).unwrap()
}

fn decode(c: &mut Criterion) {
    let mut g = c.benchmark_group("natnet_decode");
    for (name, v) in [
        ("v3_0_50_bodies", oracle::Version::new(3, 0, 0, 0)),
        ("v4_1_50_bodies", oracle::Version::new(4, 1, 0, 0)),
    ] {
        let d = frame_datagram(v, 1);
        let ours = Version::new(v.major, v.minor, 0, 0);
        g.bench_function(name, |b| {
            b.iter(|| natnet::decode_frame(black_box(&d), ours).unwrap())
        });
    }
    let v = oracle::Version::new(4, 1, 0, 0);
    let d = frame_datagram(v, 1);
    let names = (0..BODIES).map(|i| (i, format!("cf{i}"))).collect();
    let table = PoseTable::new();
    let mut t = 0u64;
    g.bench_function("v4_1_50_bodies_decode_name_publish", |b| {
        b.iter(|| {
            t += 1;
            let f = natnet::decode_frame(black_box(&d), Version::V4_1).unwrap();
            table.publish(f.to_pose_frame(
                &names,
                FrameTransform::YUpToZUp,
                Some(10_000_000),
                Timestamp::from_nanos(t),
            ));
            let mut sink = Vec::new();
            table.drain_frames(&mut sink);
            sink
        })
    });
    g.finish();
}

/// A minimal unicast NatNet server: answers NAT_CONNECT and MODELDEF requests.
async fn command_server(sock: tokio::net::UdpSocket, data_port: u16) {
    let v = oracle::Version::new(4, 1, 0, 0);
    let info = oracle::ServerInfo {
        application_name: "bench".into(),
        server_version: oracle::Version::new(3, 1, 0, 0),
        protocol_version: v,
        high_res_clock_frequency: 10_000_000,
        connection: oracle::ConnectionInfo {
            data_port,
            multicast: false,
            multicast_group: [239, 255, 42, 99],
        },
    }
    .to_datagram()
    .unwrap();
    let modeldef = modeldef_datagram(v);
    let mut buf = [0u8; 2048];
    loop {
        let Ok((n, from)) = sock.recv_from(&mut buf).await else {
            return;
        };
        match natnet::split_header(&buf[..n]).map(|h| h.0) {
            Ok(natnet::NAT_CONNECT) => drop(sock.send_to(&info, from).await),
            Ok(natnet::NAT_REQUEST_MODELDEF) => drop(sock.send_to(&modeldef, from).await),
            _ => {}
        }
    }
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn latency(c: &mut Criterion) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let data_port = StdUdp::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let cmd = rt
        .block_on(tokio::net::UdpSocket::bind("127.0.0.1:0"))
        .unwrap();
    let server = cmd.local_addr().unwrap();
    rt.spawn(command_server(cmd, data_port));
    let mut config = NatNetConfig::new(server.to_string());
    config.local = Some(std::net::Ipv4Addr::LOCALHOST);
    config.data_timeout = Duration::from_secs(60);
    let source = {
        let _guard = rt.enter();
        spawn(config, Arc::new(StdClock::new()))
    };
    let tx = StdUdp::bind("127.0.0.1:0").unwrap();
    let v = oracle::Version::new(4, 1, 0, 0);
    let mut number = 0i32;
    // Warm up until the client is connected and has the names.
    let warm = Instant::now();
    while source.latest("cf49").is_none() {
        number += 1;
        tx.send_to(&frame_datagram(v, number), ("127.0.0.1", data_port))
            .unwrap();
        std::thread::sleep(Duration::from_millis(2));
        assert!(
            warm.elapsed() < Duration::from_secs(10),
            "client never came up: {}",
            source.status()
        );
    }
    let datagrams: Vec<Vec<u8>> = (0..4000).map(|i| frame_datagram(v, 1000 + i)).collect();
    let mut next = 0usize;
    let mut one = |source: &dyn PoseSource| -> Duration {
        let d = &datagrams[next % datagrams.len()];
        let want = 1000 + (next % datagrams.len()) as u64;
        next += 1;
        let t0 = Instant::now();
        tx.send_to(d, ("127.0.0.1", data_port)).unwrap();
        loop {
            if source.latest("cf49").and_then(|p| p.frame) == Some(want) {
                return t0.elapsed();
            }
            if t0.elapsed() > Duration::from_secs(1) {
                return t0.elapsed(); // a lost datagram shows up as a 1 s outlier
            }
            // Poll like a loop that checks often, without hammering the table's lock (which
            // would slow the very publish being measured).
            for _ in 0..64 {
                std::hint::spin_loop();
            }
        }
    };
    let mut samples: Vec<Duration> = (0..2000)
        .map(|_| {
            let d = one(&source);
            // 120 Hz-like spacing is not needed for latency, but give the runtime a breath.
            std::thread::sleep(Duration::from_micros(200));
            d
        })
        .collect();
    samples.sort();
    eprintln!(
        "natnet loopback latency over {} frames: p50 {:?}, p90 {:?}, p99 {:?}, max {:?}",
        samples.len(),
        percentile(&samples, 0.5),
        percentile(&samples, 0.9),
        percentile(&samples, 0.99),
        samples[samples.len() - 1]
    );
    c.bench_function("natnet_loopback_latency", |b| {
        b.iter_custom(|iters| (0..iters).map(|_| one(&source)).sum())
    });
    drop(source);
    rt.shutdown_timeout(Duration::from_secs(1));
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_secs(1)).sample_size(20);
    targets = decode, latency
}
criterion_main!(benches);
