//! The VRPN client against a loopback server that, after reading the client's cookie, replays
//! what vrpn_server 07.38 sent in a real session (`vrpn-07.38-loopback/s2c.bin`).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use streamline_core::pose::{PoseFrame, PoseSource};
use streamline_mocap::client::StdClock;
use streamline_mocap::client::vrpn::{VrpnConfig, spawn};
use streamline_mocap::vrpn::{self, Event, Session};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

use crate::support::fixture;

fn s2c() -> Option<Vec<u8>> {
    fixture("vrpn/vrpn-07.38-loopback/s2c.bin")
}

#[test]
fn our_cookie_is_the_one_vrpn_print_devices_sent() {
    let Some(c2s) = fixture("vrpn/vrpn-07.38-loopback/c2s.bin") else {
        return;
    };
    assert_eq!(&c2s[..vrpn::COOKIE_LEN], &vrpn::client_cookie());
}

/// Decode the recording without sockets, fed in chunks of `chunk` bytes.
fn events(stream: &[u8], chunk: usize) -> Vec<Event> {
    let mut s = Session::new();
    let mut out = Vec::new();
    for c in stream.chunks(chunk) {
        s.feed(c);
        while let Some(e) = s.poll().unwrap() {
            out.push(e);
        }
    }
    assert_eq!(s.stream_offset(), stream.len(), "every byte consumed");
    out
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]
    #[test]
    fn chunking_never_changes_the_events(chunk in 1usize..5000) {
        let Some(b) = s2c() else { return Ok(()) };
        proptest::prop_assert_eq!(events(&b, chunk), events(&b, b.len()));
    }
}

#[test]
fn sans_io_session_reads_the_whole_recording() {
    let Some(b) = s2c() else { return };
    let all = events(&b, b.len());
    assert_eq!(all, events(&b, 7), "chunking must not change the events");
    let senders: Vec<_> = all
        .iter()
        .filter_map(|e| {
            if let Event::Sender { id, name } = e {
                Some((*id, name.as_str()))
            } else {
                None
            }
        })
        .collect();
    assert_eq!(
        senders,
        [
            (0, "VRPN Control"),
            (1, "Tracker0"),
            (2, "cf1"),
            (3, "vrpn_Forwarder_Brain")
        ]
    );
    let types = all
        .iter()
        .filter(|e| matches!(e, Event::Type { .. }))
        .count();
    assert_eq!(types, 25);
    let mut others = BTreeMap::new();
    for e in &all {
        if let Event::Other {
            sender, type_name, ..
        } = e
        {
            *others
                .entry((sender.as_str(), type_name.as_str()))
                .or_insert(0) += 1;
        }
    }
    assert_eq!(
        others.get(&("Tracker0", "vrpn_Tracker Velocity")),
        Some(&146)
    );
    assert_eq!(
        others.get(&("cf1", "vrpn_Tracker Acceleration")),
        Some(&144)
    );
    assert_eq!(others.get(&("cf1", "vrpn_Base pong_message")), Some(&5));
}

/// Serve `connections` sessions: read the client's cookie, check it, send the recording, close.
async fn server(listener: TcpListener, stream: Vec<u8>, connections: usize) -> usize {
    let mut served = 0;
    for _ in 0..connections {
        let (mut sock, _) = listener.accept().await.unwrap();
        let mut cookie = [0u8; vrpn::COOKIE_LEN];
        sock.read_exact(&mut cookie).await.unwrap();
        vrpn::check_cookie(&cookie).unwrap();
        sock.write_all(&stream).await.unwrap();
        sock.shutdown().await.unwrap();
        served += 1;
    }
    served
}

async fn collect(source: &dyn PoseSource, want: usize, limit: Duration) -> Vec<PoseFrame> {
    let mut frames = Vec::new();
    let end = tokio::time::Instant::now() + limit;
    while frames.len() < want && tokio::time::Instant::now() < end {
        tokio::time::sleep(Duration::from_millis(5)).await;
        source.drain_frames(&mut frames);
    }
    frames
}

fn fast_config(addr: std::net::SocketAddr) -> VrpnConfig {
    let mut c = VrpnConfig::new(addr.to_string());
    c.backoff = streamline_mocap::client::Backoff::new(
        Duration::from_millis(20),
        Duration::from_millis(200),
    );
    c
}

#[tokio::test]
async fn client_against_replayed_vrpn_server() {
    let Some(b) = s2c() else { return };
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    // Two sessions back to back: the second one proves the client reconnects after the server
    // closes, with its back-off.
    let srv = tokio::spawn(server(listener, b, 2));
    let source = spawn(fast_config(addr), Arc::new(StdClock::new()));
    let frames = collect(&source, 2 * 290, Duration::from_secs(10)).await;
    assert_eq!(
        srv.await.unwrap(),
        2,
        "the client came back for a second session"
    );
    assert_eq!(
        frames.len(),
        2 * 290,
        "146 Tracker0 + 144 cf1 reports per session"
    );

    let mut counts = BTreeMap::<(String, i32), usize>::new();
    let mut last_time = BTreeMap::<(String, i32), f64>::new();
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.bodies.len(), 1);
        let b = &f.bodies[0];
        let key = (b.name.clone(), b.sensor);
        *counts.entry(key.clone()).or_default() += 1;
        let q = b.pose.orientation;
        assert!(
            (q.norm() - 1.0).abs() < 1e-9,
            "report {i}: quaternion norm {}",
            q.norm()
        );
        assert!(b.pose.tracked && b.pose.frame.is_none());
        // Time stamps are monotone within a session (the second session repeats them).
        if i != 290 {
            if let Some(prev) = last_time.get(&key) {
                assert!(
                    b.pose.mocap_time_s >= *prev,
                    "{key:?}: time went back at report {i}"
                );
            }
        } else {
            last_time.clear();
        }
        last_time.insert(key, b.pose.mocap_time_s);
    }
    let tracker0: usize = counts
        .iter()
        .filter(|((n, _), _)| n == "Tracker0")
        .map(|(_, c)| c)
        .sum();
    assert_eq!(tracker0, 2 * 146);
    assert_eq!(counts.get(&("cf1".into(), 0)), Some(&(2 * 144)));
    assert_eq!(
        counts
            .keys()
            .map(|(n, s)| (n.as_str(), *s))
            .collect::<Vec<_>>(),
        [("Tracker0", 0), ("Tracker0", 1), ("cf1", 0)]
    );
    assert_eq!(source.bodies(), ["Tracker0", "Tracker0/1", "cf1"]);
    // The spin tracker turns about z: its quaternion keeps x = y = 0.
    let cf1 = source.latest("cf1").unwrap();
    assert!(cf1.orientation.x.abs() < 1e-12 && cf1.orientation.y.abs() < 1e-12);
    // VRPN time stamps are the server's wall clock (2026 here), seconds since the Unix epoch.
    assert!(cf1.mocap_time_s > 1.7e9, "{}", cf1.mocap_time_s);
}

#[tokio::test]
async fn tracker_filter_keeps_only_configured_names() {
    let Some(b) = s2c() else { return };
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let srv = tokio::spawn(server(listener, b, 1));
    let mut c = fast_config(addr);
    c.trackers = vec!["cf1".into()];
    let source = spawn(c, Arc::new(StdClock::new()));
    let frames = collect(&source, 144, Duration::from_secs(10)).await;
    srv.await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let mut rest = Vec::new();
    source.drain_frames(&mut rest);
    assert_eq!(frames.len() + rest.len(), 144);
    assert_eq!(source.bodies(), ["cf1"]);
}

#[tokio::test]
async fn wrong_cookie_is_reported_and_the_client_retries() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let srv = tokio::spawn(async move {
        let mut bad = vrpn::client_cookie();
        bad[11..13].copy_from_slice(b"08"); // another major version
        for _ in 0..2 {
            let (mut sock, _) = listener.accept().await.unwrap();
            sock.write_all(&bad).await.unwrap();
            // Hold the socket open: the client must hang up by itself.
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
    });
    let source = spawn(fast_config(addr), Arc::new(StdClock::new()));
    let mut status = String::new();
    for _ in 0..200 {
        tokio::time::sleep(Duration::from_millis(5)).await;
        status = source.status();
        if status.contains("unsupported VRPN version 08.38") {
            break;
        }
    }
    assert!(
        status.contains("unsupported VRPN version 08.38 at offset 11"),
        "{status}"
    );
    tokio::time::timeout(Duration::from_secs(5), srv)
        .await
        .expect("client reconnected")
        .unwrap();
    assert!(source.bodies().is_empty());
}

#[tokio::test]
async fn garbage_after_the_cookie_is_an_error_and_the_client_reconnects() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let srv = tokio::spawn(async move {
        for _ in 0..2 {
            let (mut sock, _) = listener.accept().await.unwrap();
            let mut stream = vrpn::client_cookie().to_vec();
            // A header claiming a 10-byte message: shorter than the header itself.
            stream.extend([0, 0, 0, 10]);
            stream.extend([0u8; 20]);
            sock.write_all(&stream).await.unwrap();
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
    });
    let source = spawn(fast_config(addr), Arc::new(StdClock::new()));
    let mut status = String::new();
    for _ in 0..200 {
        tokio::time::sleep(Duration::from_millis(5)).await;
        status = source.status();
        if status.contains("shorter") {
            break;
        }
    }
    assert!(
        status.contains(
            "VRPN message header: invalid at offset 24: length 10 shorter than the 24-byte header"
        ),
        "{status}"
    );
    tokio::time::timeout(Duration::from_secs(5), srv)
        .await
        .expect("client reconnected")
        .unwrap();
}

/// Our server-side encoder against what vrpn_server 07.38 put on the wire: every sender
/// description, type description and Pos_Quat report of the recording, decoded and encoded
/// again from its fields, must give back the recorded bytes exactly (header, payload, padding).
#[test]
fn encoder_reproduces_the_recorded_server_framing_byte_for_byte() {
    let Some(b) = s2c() else { return };
    assert_eq!(&b[..vrpn::COOKIE_LEN], &vrpn::server_cookie());
    let mut at = vrpn::COOKIE_LEN;
    let mut types = BTreeMap::new();
    let (mut descriptions, mut reports) = (0, 0);
    while at < b.len() {
        let m = vrpn::decode_message(&b[at..]).unwrap().unwrap();
        let raw = &b[at..at + m.consumed];
        let h = m.header;
        let mut again = Vec::new();
        match h.type_id {
            vrpn::SENDER_DESCRIPTION | vrpn::TYPE_DESCRIPTION => {
                let name = vrpn::decode_description(m.payload).unwrap();
                if h.type_id == vrpn::TYPE_DESCRIPTION {
                    types.insert(h.sender, name.clone());
                }
                vrpn::encode_message(&mut again, &h, &vrpn::encode_description(&name)).unwrap();
                descriptions += 1;
            }
            t if types.get(&t).map(String::as_str) == Some(vrpn::POS_QUAT) => {
                let r = vrpn::decode_pos_quat(m.payload).unwrap();
                vrpn::encode_message(&mut again, &h, &vrpn::encode_pos_quat(&r)).unwrap();
                reports += 1;
            }
            _ => again.extend_from_slice(raw),
        }
        assert_eq!(again, raw, "message at byte {at} (type {})", h.type_id);
        at += m.consumed;
    }
    assert_eq!(at, b.len());
    assert_eq!(descriptions, 4 + 25);
    assert_eq!(
        reports,
        146 + 144,
        "146 Tracker0 (both sensors) + 144 cf1 reports"
    );
}

/// Accept one client, swap cookies and keep the connection open, silent; the socket.
async fn silent_session(listener: &TcpListener) -> tokio::net::TcpStream {
    let (mut sock, _) = listener.accept().await.unwrap();
    let mut cookie = [0u8; vrpn::COOKIE_LEN];
    sock.read_exact(&mut cookie).await.unwrap();
    sock.write_all(&vrpn::client_cookie()).await.unwrap();
    sock
}

async fn wait_for_status(source: &dyn PoseSource, part: &str) -> String {
    let mut status = String::new();
    for _ in 0..400 {
        tokio::time::sleep(Duration::from_millis(5)).await;
        status = source.status();
        if status.contains(part) {
            break;
        }
    }
    status
}

#[tokio::test]
async fn dropping_the_source_closes_the_connection_within_a_bounded_time() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let source = spawn(fast_config(addr), Arc::new(StdClock::new()));
    let mut sock = silent_session(&listener).await;
    let status = wait_for_status(&source, "connected to").await;
    assert!(status.contains("(VRPN 07.38)"), "{status}");
    let t0 = tokio::time::Instant::now();
    drop(source);
    // The receive thread's socket is shut down at once: the server reads end of stream.
    let mut buf = [0u8; 64];
    let n = tokio::time::timeout(Duration::from_secs(2), sock.read(&mut buf))
        .await
        .expect("connection still open 2 s after the drop")
        .unwrap();
    assert_eq!(n, 0, "end of stream, not data");
    assert!(
        t0.elapsed() < streamline_mocap::client::RECV_POLL * 4,
        "closed after {:?}",
        t0.elapsed()
    );
}

#[tokio::test]
async fn a_silent_server_is_left_after_the_idle_timeout() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let mut config = fast_config(addr);
    config.idle_timeout = Duration::from_millis(150);
    let source = spawn(config, Arc::new(StdClock::new()));
    let mut first = silent_session(&listener).await;
    let t0 = tokio::time::Instant::now();
    let mut buf = [0u8; 64];
    let n = tokio::time::timeout(Duration::from_secs(2), first.read(&mut buf))
        .await
        .expect("the client never gave up on the silent server")
        .unwrap();
    assert_eq!(n, 0);
    let waited = t0.elapsed();
    assert!(
        waited >= Duration::from_millis(140) && waited < Duration::from_millis(600),
        "left after {waited:?}"
    );
    // And it comes back.
    let _second = tokio::time::timeout(Duration::from_secs(2), silent_session(&listener))
        .await
        .expect("no reconnect");
    drop(source);
}
