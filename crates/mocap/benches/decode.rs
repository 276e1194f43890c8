//! Benchmarks of the mocap paths.
//!
//! * `natnet_decode/*`: decoding one FRAMEOFDATA with 50 rigid bodies (bitstream 3.0 and 4.1,
//!   frames from the independent `natnet` crate encoder), and decode + naming + publish into a
//!   `PoseTable` (what the client does per datagram).
//! * `natnet_loopback_latency`, `vrpn_loopback_latency`: end to end on 127.0.0.1, from handing
//!   a datagram (a VRPN report) to the kernel until the pose is readable from the `PoseTable`
//!   the loop reads. Before criterion's run (spin polling), each prints p50/p90/p99/max over
//!   3000 messages to stderr for three paths, each polled two ways (spin, yield; see
//!   [`Poll`]), all measured in interleaved rounds: the floor (a thread blocked in
//!   `recv_from` / `read` that only counts), a tokio task that receives, decodes and
//!   publishes (the NatNet client's structure before its receive threads), and the client.

// A benchmark's setup panics on failure like a test.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::hint::black_box;
use std::io::{Read, Write};
use std::net::UdpSocket as StdUdp;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use ::natnet as oracle;
use criterion::{Criterion, criterion_group, criterion_main};
use streamline_core::pose::{BodyPose, PoseFrame, PoseSource, PoseTable, Quaternion, Vec3};
use streamline_core::{Clock, FrameTransform, Timestamp};
use streamline_mocap::client::natnet::{NatNetConfig, spawn};
use streamline_mocap::client::vrpn::{VrpnConfig, spawn as vrpn_spawn};
use streamline_mocap::client::{SourceHandle, StdClock};
use streamline_mocap::natnet::{self, Version};
use streamline_mocap::vrpn;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// What the VRPN client path is called in the printout.
const VRPN_CLIENT: &str = "VRPN client (vrpn-recv thread)";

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

/// How the measuring thread waits between two looks at the table.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Poll {
    /// spin about a microsecond between looks: finest resolution, but the measuring thread
    /// never gives up its core, so on 2 cores the receiver shares the other one with
    /// everything else running
    Spin,
    /// `yield_now` between looks: the receiver gets the core at once; on a loaded machine the
    /// measuring thread may itself be late to look (pessimistic)
    Yield,
}

/// One way from a socket write to something the loop can read: `send(i)` writes message
/// `i`, `seen(i)` says whether it is visible yet.
struct Path {
    name: &'static str,
    send: Box<dyn FnMut(u64)>,
    seen: Box<dyn Fn(u64) -> bool>,
    next: u64,
    /// samples with [`Poll::Spin`], [`Poll::Yield`]
    samples: [Vec<Duration>; 2],
}

impl Path {
    fn new(
        name: &'static str,
        send: impl FnMut(u64) + 'static,
        seen: impl Fn(u64) -> bool + 'static,
    ) -> Path {
        Path {
            name,
            send: Box::new(send),
            seen: Box::new(seen),
            next: 0,
            samples: [Vec::new(), Vec::new()],
        }
    }

    /// Time one message from the write until it is seen (a lost one counts as 1 s).
    fn one(&mut self, poll: Poll) -> Duration {
        let i = self.next;
        self.next += 1;
        let t0 = Instant::now();
        (self.send)(i);
        loop {
            if (self.seen)(i) {
                return t0.elapsed();
            }
            if t0.elapsed() > Duration::from_secs(1) {
                return t0.elapsed();
            }
            match poll {
                // Not too often either: a look that finds the lock free takes it.
                Poll::Spin => {
                    for _ in 0..64 {
                        std::hint::spin_loop();
                    }
                }
                Poll::Yield => std::thread::yield_now(),
            }
        }
    }

    fn percentiles(&self, poll: Poll) -> [Duration; 4] {
        let mut s = self.samples[poll as usize].clone();
        s.sort();
        [
            percentile(&s, 0.5),
            percentile(&s, 0.9),
            percentile(&s, 0.99),
            s[s.len() - 1],
        ]
    }
}

/// Measure `paths` with both ways of polling in interleaved rounds, so that they share
/// whatever load the machine has, and print the percentiles with ratios to the first path
/// (the floor) polled the same way.
fn compare(title: &str, paths: &mut [Path], rounds: usize, per_round: usize) {
    for _ in 0..rounds {
        for poll in [Poll::Spin, Poll::Yield] {
            for p in paths.iter_mut() {
                for _ in 0..per_round {
                    let d = p.one(poll);
                    p.samples[poll as usize].push(d);
                    // A breath between messages, as between mocap frames.
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
        }
    }
    eprintln!(
        "{title}: {} messages per path and poll, {rounds} interleaved rounds",
        rounds * per_round
    );
    for poll in [Poll::Spin, Poll::Yield] {
        let floor = paths[0].percentiles(poll);
        for p in paths.iter() {
            let [p50, p90, p99, max] = p.percentiles(poll);
            eprintln!(
                "  {:<5} {:<34} p50 {:>8.1?}  p90 {:>8.1?}  p99 {:>8.1?}  max {:>8.1?}  (p50 x{:.2}, p99 x{:.2} the floor)",
                format!("{poll:?}"),
                p.name,
                p50,
                p90,
                p99,
                max,
                p50.as_secs_f64() / floor[0].as_secs_f64(),
                p99.as_secs_f64() / floor[2].as_secs_f64(),
            );
        }
    }
}

fn runtime() -> tokio::runtime::Runtime {
    // One worker: the runtime shares the 2 cores with the loop, as in the station.
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap()
}

fn udp_pair() -> (StdUdp, StdUdp) {
    let rx = StdUdp::bind("127.0.0.1:0").unwrap();
    let tx = StdUdp::bind("127.0.0.1:0").unwrap();
    tx.connect(rx.local_addr().unwrap()).unwrap();
    (tx, rx)
}

fn frames(v: oracle::Version, n: usize) -> Arc<Vec<Vec<u8>>> {
    Arc::new((0..n).map(|i| frame_datagram(v, 1000 + i as i32)).collect())
}

/// Frame `i` of a path sending `datagrams` in a cycle: its frame number.
fn frame_number(datagrams: &[Vec<u8>], i: u64) -> u64 {
    1000 + i % datagrams.len() as u64
}

/// Send datagram `i` of `datagrams` (in a cycle) on `tx`.
fn udp_sender(tx: StdUdp, datagrams: Arc<Vec<Vec<u8>>>) -> impl FnMut(u64) {
    move |i| {
        tx.send(&datagrams[(i % datagrams.len() as u64) as usize])
            .unwrap();
    }
}

/// Whether `table` shows frame `i` of `datagrams` for the last body. The look never waits
/// for the lock (a busy table is "not yet"), so the measuring thread never sleeps on it.
fn pose_seen(table: PoseTable, datagrams: Arc<Vec<Vec<u8>>>) -> impl Fn(u64) -> bool {
    move |i| {
        table.try_latest("cf49").flatten().and_then(|p| p.frame)
            == Some(frame_number(&datagrams, i))
    }
}

/// The floor: a thread blocked in `recv_from` that only counts datagrams.
fn udp_floor(datagrams: Arc<Vec<Vec<u8>>>) -> Path {
    let (tx, rx) = udp_pair();
    let count = Arc::new(AtomicU64::new(0));
    let c = count.clone();
    std::thread::spawn(move || {
        let mut buf = vec![0u8; 65536];
        while rx.recv_from(&mut buf).is_ok() {
            c.fetch_add(1, Ordering::Release);
        }
    });
    Path::new(
        "floor: blocking recv_from, count only",
        udp_sender(tx, datagrams),
        move |i| count.load(Ordering::Acquire) > i,
    )
}

/// The client's structure before the receive threads: a tokio task awaiting `recv_from`,
/// then decode, naming and publish.
fn udp_tokio_task(rt: &tokio::runtime::Runtime, datagrams: Arc<Vec<Vec<u8>>>) -> Path {
    let (tx, rx) = udp_pair();
    rx.set_nonblocking(true).unwrap();
    let table = PoseTable::new();
    let t = table.clone();
    let names: BTreeMap<i32, String> = (0..BODIES).map(|i| (i, format!("cf{i}"))).collect();
    let clock = StdClock::new();
    rt.spawn(async move {
        let rx = tokio::net::UdpSocket::from_std(rx).unwrap();
        let mut buf = vec![0u8; 65536];
        while let Ok((n, _)) = rx.recv_from(&mut buf).await {
            let received = clock.now();
            if let Ok(f) = natnet::decode_frame(&buf[..n], Version::V4_1) {
                t.publish(f.to_pose_frame(
                    &names,
                    FrameTransform::Identity,
                    Some(10_000_000),
                    received,
                ));
            }
        }
    });
    Path::new(
        "tokio task: recv, decode, publish",
        udp_sender(tx, datagrams.clone()),
        pose_seen(table, datagrams),
    )
}

/// The NatNet client, unicast to its data port, as the loop holds it.
fn natnet_client(
    rt: &tokio::runtime::Runtime,
    datagrams: Arc<Vec<Vec<u8>>>,
) -> (Path, SourceHandle) {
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
    // Warm up until the client is connected and has the names (from an unconnected socket:
    // the data port is not bound before the handshake, and a connected one would report it).
    let warm_tx = StdUdp::bind("127.0.0.1:0").unwrap();
    let v = oracle::Version::new(4, 1, 0, 0);
    let warm = Instant::now();
    let mut number = 0;
    while source.latest("cf49").is_none() {
        number += 1;
        let _ = warm_tx.send_to(&frame_datagram(v, number), ("127.0.0.1", data_port));
        std::thread::sleep(Duration::from_millis(2));
        assert!(
            warm.elapsed() < Duration::from_secs(10),
            "client never came up: {}",
            source.status()
        );
    }
    let tx = StdUdp::bind("127.0.0.1:0").unwrap();
    tx.connect(("127.0.0.1", data_port)).unwrap();
    // What `SourceHandle::latest` reads, and so the loop.
    let view = source.table().clone();
    let path = Path::new(
        "NatNet client (natnet-data thread)",
        udp_sender(tx, datagrams.clone()),
        pose_seen(view, datagrams),
    );
    (path, source)
}

fn latency(c: &mut Criterion) {
    let rt = runtime();
    let v = oracle::Version::new(4, 1, 0, 0);
    let datagrams = frames(v, 4000);
    let (client, source) = natnet_client(&rt, datagrams.clone());
    let mut paths = [
        udp_floor(datagrams.clone()),
        udp_tokio_task(&rt, datagrams.clone()),
        client,
    ];
    compare(
        "NatNet loopback latency, datagram write to pose readable by the loop (50 bodies, 4.1)",
        &mut paths,
        5,
        600,
    );
    let [_, _, client] = &mut paths;
    c.bench_function("natnet_loopback_latency", |b| {
        b.iter_custom(|iters| (0..iters).map(|_| client.one(Poll::Spin)).sum())
    });
    drop(source);
    rt.shutdown_timeout(Duration::from_secs(1));
}

/// A VRPN message: header (big-endian), payload padded to 8 bytes (vrpn.rs framing).
fn vrpn_message(secs: u32, sender: i32, type_id: i32, payload: &[u8]) -> Vec<u8> {
    let mut m = Vec::new();
    m.extend((24 + payload.len() as u32).to_be_bytes());
    m.extend(secs.to_be_bytes());
    m.extend(0u32.to_be_bytes());
    m.extend(sender.to_be_bytes());
    m.extend(type_id.to_be_bytes());
    m.extend(0u32.to_be_bytes());
    m.extend(payload);
    m.resize(m.len().div_ceil(8) * 8, 0);
    m
}

fn vrpn_description(name: &str) -> Vec<u8> {
    let mut p = (name.len() as u32 + 1).to_be_bytes().to_vec();
    p.extend(name.as_bytes());
    p.push(0);
    p
}

/// Pos_Quat report `i` of tracker `cf1` (sender 0, type 0): its time stamp is `i + 1` s.
fn vrpn_report(i: u64) -> Vec<u8> {
    let mut p = Vec::new();
    p.extend(0i32.to_be_bytes());
    p.extend(0i32.to_be_bytes());
    for x in [0.5f64, 1.0, 1.5, 0.0, 0.0, 0.0, 1.0] {
        p.extend(x.to_be_bytes());
    }
    vrpn_message(i as u32 + 1, 0, 0, &p)
}

/// A VRPN server's side of a connection on loopback: accept one client, swap cookies, name
/// sender 0 `cf1` and type 0 Pos_Quat; returns the socket to write reports on.
fn vrpn_server(listener: &std::net::TcpListener) -> std::net::TcpStream {
    let (mut s, _) = listener.accept().unwrap();
    s.set_nodelay(true).unwrap();
    let mut cookie = [0u8; vrpn::COOKIE_LEN];
    s.read_exact(&mut cookie).unwrap();
    s.write_all(&vrpn::client_cookie()).unwrap();
    s.write_all(&vrpn_message(
        0,
        0,
        vrpn::SENDER_DESCRIPTION,
        &vrpn_description("cf1"),
    ))
    .unwrap();
    s.write_all(&vrpn_message(
        0,
        0,
        vrpn::TYPE_DESCRIPTION,
        &vrpn_description(vrpn::POS_QUAT),
    ))
    .unwrap();
    s
}

fn vrpn_sender(mut s: std::net::TcpStream) -> impl FnMut(u64) {
    move |i| s.write_all(&vrpn_report(i)).unwrap()
}

fn vrpn_seen(table: PoseTable) -> impl Fn(u64) -> bool {
    move |i| table.try_latest("cf1").flatten().map(|p| p.mocap_time_s) == Some(i as f64 + 1.0)
}

/// The floor: a thread blocked in `read` on the connection, counting whole reports.
fn vrpn_floor() -> Path {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let mut client = std::net::TcpStream::connect(listener.local_addr().unwrap()).unwrap();
    client.write_all(&vrpn::client_cookie()).unwrap();
    let server = vrpn_server(&listener);
    let bytes = Arc::new(AtomicU64::new(0));
    let b = bytes.clone();
    std::thread::spawn(move || {
        let mut buf = vec![0u8; 16 * 1024];
        while let Ok(n) = client.read(&mut buf) {
            if n == 0 {
                return;
            }
            b.fetch_add(n as u64, Ordering::Release);
        }
    });
    // The cookie and the two descriptions come first.
    let preamble = (vrpn::COOKIE_LEN
        + vrpn_message(0, 0, -1, &vrpn_description("cf1")).len()
        + vrpn_message(0, 0, -2, &vrpn_description(vrpn::POS_QUAT)).len())
        as u64;
    let report = vrpn_report(0).len() as u64;
    Path::new(
        "floor: blocking read, count only",
        vrpn_sender(server),
        move |i| bytes.load(Ordering::Acquire) >= preamble + (i + 1) * report,
    )
}

/// A tokio task reading the connection, feeding a VRPN session and publishing.
fn vrpn_tokio_task(rt: &tokio::runtime::Runtime) -> Path {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let table = PoseTable::new();
    let t = table.clone();
    rt.spawn(async move {
        let mut sock = tokio::net::TcpStream::connect(addr).await.unwrap();
        sock.set_nodelay(true).unwrap();
        sock.write_all(&vrpn::client_cookie()).await.unwrap();
        let mut session = vrpn::Session::new();
        let mut buf = vec![0u8; 16 * 1024];
        let clock = StdClock::new();
        while let Ok(n @ 1..) = sock.read(&mut buf).await {
            let received = clock.now();
            session.feed(&buf[..n]);
            while let Ok(Some(e)) = session.poll() {
                if let vrpn::Event::Tracker {
                    tracker,
                    report,
                    time_s,
                } = e
                {
                    let [x, y, z] = report.position;
                    let [qx, qy, qz, qw] = report.quat;
                    let mut pose = BodyPose::tracked(
                        Vec3::new(x, y, z),
                        Quaternion::new(qx, qy, qz, qw),
                        received,
                    );
                    pose.mocap_time_s = time_s;
                    t.publish(PoseFrame::single(&tracker, pose));
                }
            }
        }
    });
    let server = vrpn_server(&listener);
    Path::new(
        "tokio task: read, decode, publish",
        vrpn_sender(server),
        vrpn_seen(table),
    )
}

/// The VRPN client as the loop holds it.
fn vrpn_client_path(rt: &tokio::runtime::Runtime) -> (Path, SourceHandle) {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let config = VrpnConfig::new(listener.local_addr().unwrap().to_string());
    let source = {
        let _guard = rt.enter();
        vrpn_spawn(config, Arc::new(StdClock::new()))
    };
    let server = vrpn_server(&listener);
    let table = source.table().clone();
    (
        Path::new(VRPN_CLIENT, vrpn_sender(server), vrpn_seen(table)),
        source,
    )
}

fn vrpn_latency(c: &mut Criterion) {
    let rt = runtime();
    let (client, source) = vrpn_client_path(&rt);
    let mut paths = [vrpn_floor(), vrpn_tokio_task(&rt), client];
    compare(
        "VRPN loopback latency, report write to pose readable by the loop (TCP, one tracker)",
        &mut paths,
        5,
        600,
    );
    let [_, _, client] = &mut paths;
    c.bench_function("vrpn_loopback_latency", |b| {
        b.iter_custom(|iters| (0..iters).map(|_| client.one(Poll::Spin)).sum())
    });
    drop(source);
    rt.shutdown_timeout(Duration::from_secs(1));
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_secs(1)).sample_size(20);
    targets = decode, latency, vrpn_latency
}
criterion_main!(benches);
