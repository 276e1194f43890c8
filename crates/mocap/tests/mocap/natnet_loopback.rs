//! The full NatNet client against a replay server built here: it answers NAT_CONNECT and
//! NAT_REQUEST_MODELDEF with the packets Motive 2.1 sent in the recorded session and then
//! streams the 518 recorded frames, multicast (TTL 0, interface 127.0.0.1) or unicast.
//! Real sockets on 127.0.0.1, ephemeral ports; no broadcast discovery.

use std::net::{Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use streamline_core::pose::{PoseFrame, PoseSource};
use streamline_core::{FrameTransform, Timestamp};
use streamline_mocap::client::StdClock;
use streamline_mocap::client::natnet::{NatNetConfig, spawn};
use streamline_mocap::natnet::{self, Message, Version};
use streamline_mocap::pcapng;
use tokio::net::UdpSocket;

use crate::support::natnet as fixture;

/// What Motive sent in the recorded session.
struct Recorded {
    server_info: Vec<u8>,
    modeldef: Vec<u8>,
    frames: Vec<Vec<u8>>,
}

fn recorded() -> Option<Recorded> {
    let capture = pcapng::parse(&fixture("raw/traffic.pcapng")?).unwrap();
    let mut r = Recorded {
        server_info: Vec::new(),
        modeldef: Vec::new(),
        frames: Vec::new(),
    };
    for d in capture.datagrams {
        match natnet::split_header(&d.payload).unwrap().0 {
            natnet::NAT_SERVERINFO if r.server_info.is_empty() => r.server_info = d.payload,
            natnet::NAT_MODELDEF => r.modeldef = d.payload,
            natnet::NAT_FRAMEOFDATA => r.frames.push(d.payload),
            _ => {}
        }
    }
    assert_eq!(r.frames.len(), 518);
    Some(r)
}

#[derive(Clone, Copy, PartialEq)]
enum Mode {
    /// frames to `239.255.42.99:<port>`
    Multicast(u16),
    /// frames to the client's command socket
    Unicast,
}

/// Answer the client's commands and stream the frames once MODELDEF was asked for; count the
/// keep-alives.
async fn serve(cmd: UdpSocket, rec: Recorded, mode: Mode, keepalives: Arc<AtomicUsize>) {
    let mut buf = [0u8; 2048];
    let mut streaming = None;
    loop {
        let (n, client) = cmd.recv_from(&mut buf).await.unwrap();
        let (id, _) = natnet::split_header(&buf[..n]).unwrap();
        match id {
            natnet::NAT_CONNECT => {
                let mut info = rec.server_info.clone();
                if mode == Mode::Unicast {
                    info[4 + 274] = 0; // the recorded server multicast; tell this client it is unicast
                }
                cmd.send_to(&info, client).await.unwrap();
            }
            natnet::NAT_REQUEST_MODELDEF => {
                cmd.send_to(&rec.modeldef, client).await.unwrap();
                if streaming.is_none() {
                    let frames = rec.frames.clone();
                    streaming = Some(tokio::spawn(stream(frames, mode, client)));
                }
            }
            natnet::NAT_KEEPALIVE => {
                keepalives.fetch_add(1, Ordering::SeqCst);
            }
            other => panic!("unexpected message id {other} from the client"),
        }
    }
}

async fn stream(frames: Vec<Vec<u8>>, mode: Mode, client: SocketAddr) {
    tokio::time::sleep(Duration::from_millis(50)).await;
    let (sock, to) = match mode {
        Mode::Multicast(port) => {
            // Bound to 127.0.0.1, Linux sends multicast out of lo; TTL 0 keeps it on this host.
            let s = UdpSocket::bind("127.0.0.1:0").await.unwrap();
            s.set_multicast_ttl_v4(0).unwrap();
            s.set_multicast_loop_v4(true).unwrap();
            (s, SocketAddr::from((natnet::DEFAULT_MULTICAST_GROUP, port)))
        }
        Mode::Unicast => (UdpSocket::bind("127.0.0.1:0").await.unwrap(), client),
    };
    for f in &frames {
        sock.send_to(f, to).await.unwrap();
        // ~1 kHz: fast, yet far from filling the receive buffer if the client stalls a while.
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("0.0.0.0:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

async fn collect(source: &dyn PoseSource, want: usize) -> Vec<PoseFrame> {
    let mut frames = Vec::new();
    let end = tokio::time::Instant::now() + Duration::from_secs(10);
    while frames.len() < want && tokio::time::Instant::now() < end {
        tokio::time::sleep(Duration::from_millis(5)).await;
        source.drain_frames(&mut frames);
    }
    frames
}

fn check_against_capture(frames: &[PoseFrame], rec: &Recorded) {
    let numbers: Vec<u64> = frames.iter().filter_map(|f| f.frame).collect();
    assert_eq!(
        numbers,
        (162_734..=163_251).collect::<Vec<u64>>(),
        "every frame, in order"
    );
    for (f, wire) in frames.iter().zip(&rec.frames) {
        let want = natnet::decode_frame(wire, Version::V3_0).unwrap();
        assert_eq!(f.bodies.len(), 1);
        let b = &f.bodies[0];
        assert_eq!(b.name, "RaceQuad", "named from the recorded MODELDEF");
        let rb = want.rigid_bodies[0];
        assert_eq!(b.pose.position.x, f64::from(rb.position[0]));
        assert_eq!(b.pose.orientation.w, f64::from(rb.orientation[3]));
        assert_eq!(b.pose.tracked, rb.tracking_valid());
        assert_eq!(b.pose.mocap_time_s, want.timing.timestamp_s);
    }
}

#[tokio::test]
async fn client_against_multicast_replay_server() {
    let Some(rec) = recorded() else { return };
    let cmd = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let server = cmd.local_addr().unwrap();
    let port = free_udp_port();
    let keepalives = Arc::new(AtomicUsize::new(0));
    let frames_wire = Recorded {
        server_info: rec.server_info.clone(),
        modeldef: rec.modeldef.clone(),
        frames: rec.frames.clone(),
    };
    let srv = tokio::spawn(serve(
        cmd,
        frames_wire,
        Mode::Multicast(port),
        keepalives.clone(),
    ));

    let mut config = NatNetConfig::new(server.to_string());
    config.local = Some(Ipv4Addr::LOCALHOST);
    config.data_port = Some(port); // the recorded SERVERINFO says 1511
    config.keepalive = Duration::from_millis(20);
    let source = spawn(config, Arc::new(StdClock::new()));
    let frames = collect(&source, 518).await;
    assert_eq!(frames.len(), 518, "status: {}", source.status());
    check_against_capture(&frames, &rec);
    assert!(
        source.status().contains("NatNet 3.0.0.0"),
        "{}",
        source.status()
    );
    assert!(source.status().contains("streaming"), "{}", source.status());
    let stats = source.stats("RaceQuad", Timestamp::ZERO).unwrap();
    assert_eq!(
        (stats.updates, stats.frames_skipped, stats.untracked),
        (518, 0, 0)
    );
    // Motive's exposure-to-transmit latency of the first frame was 5.50 ms (SampleClient).
    let lat = stats.mocap_latency.unwrap().as_secs_f64() * 1e3;
    assert!(lat > 1.0 && lat < 20.0, "{lat} ms");
    assert_eq!(
        keepalives.load(Ordering::SeqCst),
        0,
        "no keep-alive in multicast"
    );
    srv.abort();
}

#[tokio::test]
async fn client_in_unicast_sends_keepalives() {
    let Some(rec) = recorded() else { return };
    let cmd = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let server = cmd.local_addr().unwrap();
    let keepalives = Arc::new(AtomicUsize::new(0));
    let srv = tokio::spawn(serve(
        cmd,
        Recorded {
            server_info: rec.server_info.clone(),
            modeldef: rec.modeldef.clone(),
            frames: rec.frames.clone(),
        },
        Mode::Unicast,
        keepalives.clone(),
    ));
    let mut config = NatNetConfig::new(server.to_string());
    config.local = Some(Ipv4Addr::LOCALHOST);
    config.data_port = Some(free_udp_port());
    config.keepalive = Duration::from_millis(20);
    config.transform = FrameTransform::YUpToZUp;
    let source = spawn(config, Arc::new(StdClock::new()));
    let frames = collect(&source, 518).await;
    assert_eq!(frames.len(), 518, "status: {}", source.status());
    assert!(
        keepalives.load(Ordering::SeqCst) >= 3,
        "keep-alives: {}",
        keepalives.load(Ordering::SeqCst)
    );
    // y-up conversion: Motive's height (y = 1.45 m) is our z.
    let first = natnet::decode_frame(&rec.frames[0], Version::V3_0)
        .unwrap()
        .rigid_bodies[0];
    let p = frames[0].bodies[0].pose.position;
    assert_eq!(
        (p.x, p.y, p.z),
        (
            f64::from(first.position[0]),
            -f64::from(first.position[2]),
            f64::from(first.position[1])
        )
    );
    assert!(p.z > 1.4, "{p:?}");
    srv.abort();
}

#[tokio::test]
async fn server_speaking_an_unsupported_version_is_reported() {
    let Some(rec) = recorded() else { return };
    let cmd = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let server = cmd.local_addr().unwrap();
    let srv = tokio::spawn(async move {
        let mut buf = [0u8; 2048];
        loop {
            let (_, client) = cmd.recv_from(&mut buf).await.unwrap();
            let mut info = rec.server_info.clone();
            info[4 + 260] = 2; // NatNet 2.0
            cmd.send_to(&info, client).await.unwrap();
        }
    });
    let source = spawn(
        NatNetConfig::new(server.to_string()),
        Arc::new(StdClock::new()),
    );
    let mut status = String::new();
    for _ in 0..200 {
        tokio::time::sleep(Duration::from_millis(5)).await;
        status = source.status();
        if status.contains("supported") {
            break;
        }
    }
    assert!(
        status.contains("speaks NatNet 2.0.0.0, supported: 3.0, 3.1, 4.0, 4.1"),
        "{status}"
    );
    srv.abort();
}

#[test]
fn recorded_messages_decode() {
    let Some(rec) = recorded() else { return };
    assert!(matches!(
        natnet::decode(&rec.server_info, Version::V3_0).unwrap(),
        Message::ServerInfo(_)
    ));
    assert!(matches!(
        natnet::decode(&rec.modeldef, Version::V3_0).unwrap(),
        Message::ModelDef(_)
    ));
}

#[tokio::test]
async fn garbage_datagrams_are_counted_and_the_stream_goes_on() {
    let Some(rec) = recorded() else { return };
    let cmd = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let server = cmd.local_addr().unwrap();
    let good = rec.frames[0].clone();
    let srv = tokio::spawn(async move {
        let mut buf = [0u8; 2048];
        loop {
            let (n, client) = cmd.recv_from(&mut buf).await.unwrap();
            match natnet::split_header(&buf[..n]).unwrap().0 {
                natnet::NAT_CONNECT => {
                    let mut info = rec.server_info.clone();
                    info[4 + 274] = 0; // unicast: frames come to the command socket
                    cmd.send_to(&info, client).await.unwrap();
                }
                natnet::NAT_REQUEST_MODELDEF => {
                    cmd.send_to(&rec.modeldef, client).await.unwrap();
                    let mut truncated = good.clone();
                    truncated.truncate(100);
                    let mut oversized = good.clone();
                    oversized.extend([0u8; 40]);
                    let mut bad_tag = good.clone();
                    let n = bad_tag.len();
                    bad_tag[n - 1] = 1;
                    for bad in [vec![7, 0], truncated, oversized, bad_tag, vec![0xff; 1400]] {
                        cmd.send_to(&bad, client).await.unwrap();
                    }
                    cmd.send_to(&good, client).await.unwrap();
                }
                _ => {}
            }
        }
    });
    let mut config = NatNetConfig::new(server.to_string());
    config.local = Some(Ipv4Addr::LOCALHOST);
    config.data_port = Some(free_udp_port());
    let source = spawn(config, Arc::new(StdClock::new()));
    let frames = collect(&source, 1).await;
    assert_eq!(
        frames.len(),
        1,
        "the good frame after the garbage: {}",
        source.status()
    );
    assert_eq!(frames[0].frame, Some(162_734));
    // The 2-byte, truncated, oversized and wrong-tag frames are errors; the 0xff datagram is
    // not a frame (id 65535) and is ignored.
    let status = source.status();
    assert!(
        status.contains("4 bad frames so far, last: NAT_FRAMEOFDATA suffix: invalid at offset 332: end-of-data tag 16777216"),
        "{status}"
    );
    srv.abort();
}

#[tokio::test]
async fn silent_server_gets_a_new_handshake_after_the_data_timeout() {
    let Some(rec) = recorded() else { return };
    let cmd = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let server = cmd.local_addr().unwrap();
    let connects = Arc::new(AtomicUsize::new(0));
    let seen = connects.clone();
    let srv = tokio::spawn(async move {
        let mut buf = [0u8; 2048];
        loop {
            let (n, client) = cmd.recv_from(&mut buf).await.unwrap();
            if natnet::split_header(&buf[..n]).unwrap().0 == natnet::NAT_CONNECT {
                seen.fetch_add(1, Ordering::SeqCst);
                let mut info = rec.server_info.clone();
                info[4 + 274] = 0;
                cmd.send_to(&info, client).await.unwrap();
            }
        }
    });
    let mut config = NatNetConfig::new(server.to_string());
    config.local = Some(Ipv4Addr::LOCALHOST);
    config.data_port = Some(free_udp_port());
    config.data_timeout = Duration::from_millis(100);
    let source = spawn(config, Arc::new(StdClock::new()));
    let end = tokio::time::Instant::now() + Duration::from_secs(5);
    while connects.load(Ordering::SeqCst) < 3 && tokio::time::Instant::now() < end {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(
        connects.load(Ordering::SeqCst) >= 3,
        "NAT_CONNECT sent {} times",
        connects.load(Ordering::SeqCst)
    );
    assert!(source.bodies().is_empty());
    srv.abort();
}
