//! The NatNet client's receive threads against a synthetic NatNet 4.1 server (frames from the
//! independent `natnet` crate encoder): frames go to the client's data port, which a blocking
//! thread reads. Needs no fixture.

use std::net::{Ipv4Addr, SocketAddr, UdpSocket as StdUdp};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use ::natnet as oracle;
use streamline_core::pose::{PoseFrame, PoseSource};
use streamline_mocap::client::natnet::{NatNetConfig, spawn};
use streamline_mocap::client::{Backoff, RECV_POLL, SourceHandle, StdClock};
use streamline_mocap::natnet;
use tokio::net::UdpSocket;

const V: oracle::Version = oracle::Version {
    major: 4,
    minor: 1,
    build: 0,
    revision: 0,
};

/// What the synthetic server has been asked and will answer.
#[derive(Default)]
struct Server {
    /// rigid bodies `cf0..cf<n>` its MODELDEF describes
    bodies: AtomicUsize,
    modeldef_requests: AtomicUsize,
    connects: AtomicUsize,
}

fn modeldef(bodies: usize) -> Vec<u8> {
    let datasets = (0..bodies as i32)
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
    oracle::ModelDef { datasets }.to_datagram(V).unwrap()
}

/// A unicast server: answers NAT_CONNECT (frames go to `data_port`) and MODELDEF requests.
async fn serve(sock: UdpSocket, data_port: u16, server: Arc<Server>) {
    let info = oracle::ServerInfo {
        application_name: "synthetic".into(),
        server_version: oracle::Version::new(3, 1, 0, 0),
        protocol_version: V,
        high_res_clock_frequency: 10_000_000,
        connection: oracle::ConnectionInfo {
            data_port,
            multicast: false,
            multicast_group: [239, 255, 42, 99],
        },
    }
    .to_datagram()
    .unwrap();
    let mut buf = [0u8; 2048];
    loop {
        let (n, from) = sock.recv_from(&mut buf).await.unwrap();
        match natnet::split_header(&buf[..n]).map(|h| h.0) {
            Ok(natnet::NAT_CONNECT) => {
                server.connects.fetch_add(1, Ordering::SeqCst);
                sock.send_to(&info, from).await.unwrap();
            }
            Ok(natnet::NAT_REQUEST_MODELDEF) => {
                server.modeldef_requests.fetch_add(1, Ordering::SeqCst);
                let m = modeldef(server.bodies.load(Ordering::SeqCst));
                sock.send_to(&m, from).await.unwrap();
            }
            _ => {}
        }
    }
}

fn frame(number: i32, bodies: usize) -> Vec<u8> {
    let planned: Vec<_> = (0..bodies as i32)
        .map(|i| oracle::PlannedBody::tracked(i, [i as f32, 0.5, 1.0], [0.0, 0.0, 0.0, 1.0]))
        .collect();
    oracle::SyntheticServer::new(V, 10_000_000)
        .datagram(number, f64::from(number) / 120.0, &planned)
        .unwrap()
}

fn free_port() -> u16 {
    StdUdp::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The server task, the client's data port and a socket to send frames to it from.
struct Rig {
    server: Arc<Server>,
    data: SocketAddr,
    tx: StdUdp,
    srv: tokio::task::JoinHandle<()>,
}

impl Rig {
    /// A server describing `bodies` bodies and a unicast client of it.
    async fn start(bodies: usize, data_timeout: Duration) -> (Rig, SourceHandle) {
        let cmd = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let addr = cmd.local_addr().unwrap();
        let port = free_port();
        let server = Arc::new(Server::default());
        server.bodies.store(bodies, Ordering::SeqCst);
        let srv = tokio::spawn(serve(cmd, port, server.clone()));
        let mut config = NatNetConfig::new(addr.to_string());
        config.local = Some(Ipv4Addr::LOCALHOST);
        config.data_timeout = data_timeout;
        config.backoff = Backoff::new(Duration::from_millis(10), Duration::from_millis(50));
        let rig = Rig {
            server,
            data: SocketAddr::from((Ipv4Addr::LOCALHOST, port)),
            tx: StdUdp::bind("127.0.0.1:0").unwrap(),
            srv,
        };
        (rig, spawn(config, Arc::new(StdClock::new())))
    }

    fn send(&self, bytes: &[u8]) {
        self.tx.send_to(bytes, self.data).unwrap();
    }

    /// Send frame `number` with `bodies` bodies (again every 20 ms, for a client still
    /// connecting) until `source` shows it for `body`; whether it did within 5 s.
    async fn deliver(&self, source: &SourceHandle, number: i32, bodies: usize, body: &str) -> bool {
        let d = frame(number, bodies);
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end {
            self.send(&d);
            for _ in 0..20 {
                tokio::time::sleep(Duration::from_millis(1)).await;
                if source.latest(body).and_then(|p| p.frame) == Some(number as u64) {
                    return true;
                }
            }
        }
        false
    }
}

impl Drop for Rig {
    fn drop(&mut self) {
        self.srv.abort();
    }
}

/// How long until `addr` can be bound again (the client's socket on it was closed).
async fn until_free(addr: SocketAddr) -> Duration {
    let t0 = Instant::now();
    loop {
        if StdUdp::bind(addr).is_ok() {
            return t0.elapsed();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(2),
            "{addr} still held after 2 s"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

#[tokio::test]
async fn dropping_the_source_stops_the_data_thread_within_a_bounded_time() {
    let (rig, source) = Rig::start(1, Duration::from_secs(30)).await;
    assert!(
        rig.deliver(&source, 1, 1, "cf0").await,
        "{}",
        source.status()
    );
    assert!(
        StdUdp::bind(rig.data).is_err(),
        "the client's data thread holds the data port"
    );
    drop(source);
    // The thread is woken at once; at worst it sees the stop flag after one RECV_POLL.
    let took = until_free(rig.data).await;
    assert!(took < RECV_POLL * 4, "data thread ended after {took:?}");
}

#[tokio::test]
async fn a_new_session_gets_the_data_port_back_after_a_data_timeout() {
    let (rig, source) = Rig::start(1, Duration::from_millis(150)).await;
    assert!(
        rig.deliver(&source, 1, 1, "cf0").await,
        "{}",
        source.status()
    );
    // Silence: the session ends, its data thread is joined, a new session binds the port.
    let end = Instant::now() + Duration::from_secs(5);
    while rig.server.connects.load(Ordering::SeqCst) < 2 && Instant::now() < end {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(
        rig.server.connects.load(Ordering::SeqCst) >= 2,
        "no new handshake"
    );
    assert!(
        rig.deliver(&source, 2, 1, "cf0").await,
        "frames on the data port after the reconnect: {}",
        source.status()
    );
}

#[tokio::test]
async fn frames_are_published_across_a_model_definition_update() {
    let (rig, source) = Rig::start(2, Duration::from_secs(30)).await;
    assert!(
        rig.deliver(&source, 1, 2, "cf1").await,
        "{}",
        source.status()
    );
    assert_eq!(rig.server.modeldef_requests.load(Ordering::SeqCst), 1);
    // A third body appears: the frame carrying its unknown id makes the client ask for
    // MODELDEF again (at most once a second), and the server now describes it.
    rig.server.bodies.store(3, Ordering::SeqCst);
    let t0 = Instant::now();
    let mut number = 2;
    while source.latest("cf2").is_none() && t0.elapsed() < Duration::from_secs(5) {
        rig.send(&frame(number, 3));
        number += 1;
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(
        source.latest("cf2").is_some(),
        "the new body was never named: {:?}",
        source.bodies()
    );
    assert_eq!(rig.server.modeldef_requests.load(Ordering::SeqCst), 2);
    // Meanwhile every frame was published, the unknown body as `#2` until it was named.
    let mut frames: Vec<PoseFrame> = Vec::new();
    source.drain_frames(&mut frames);
    let numbers: Vec<u64> = frames.iter().filter_map(|f| f.frame).collect();
    let want: Vec<u64> = (1..number as u64).collect();
    assert_eq!(numbers, want);
    assert!(source.latest("#2").is_some(), "{:?}", source.bodies());
    // And frames keep coming under the new names.
    assert!(rig.deliver(&source, number, 3, "cf2").await);
    assert_eq!(
        source.latest("cf0").and_then(|p| p.frame),
        Some(number as u64)
    );
}

#[tokio::test]
async fn garbage_on_the_data_port_is_survived() {
    let (rig, source) = Rig::start(1, Duration::from_secs(30)).await;
    assert!(
        rig.deliver(&source, 1, 1, "cf0").await,
        "{}",
        source.status()
    );
    let good = frame(2, 1);
    let mut truncated = good.clone();
    truncated.truncate(good.len() / 2);
    let mut oversized = good.clone();
    oversized.extend([0u8; 40]);
    let mut noise = vec![0u8; 1400];
    let mut x = 0x2545_f491_u32;
    for b in &mut noise {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        *b = x as u8;
    }
    noise[..2].copy_from_slice(&[7, 0]); // noise that claims to be a frame
    for bad in [
        vec![],
        vec![7, 0],
        truncated,
        oversized,
        noise,
        vec![0xff; 9000],
    ] {
        rig.send(&bad);
    }
    assert!(
        rig.deliver(&source, 2, 1, "cf0").await,
        "the good frame after the garbage: {}",
        source.status()
    );
    // The four that start like a frame are counted as bad frames.
    let status = source.status();
    assert!(status.contains("4 bad frames"), "{status}");
    assert!(rig.deliver(&source, 3, 1, "cf0").await, "and the next one");
}
