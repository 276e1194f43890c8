//! A small VRPN tracker server over TCP, the peer of [`crate::client::vrpn`]: what a
//! simulator serves so that the station's live path can be flown without a motion-capture
//! system (`streamline sim serve --mocap-port`).
//!
//! What it does on the wire, as vrpn_server 07.38 does it for a TCP-only client (vrpn/vrpn:
//! vrpn_Connection.C; `shared/docs/mocap-protocols.md` §1.2-1.6):
//!
//! * on accept it writes its 24-byte cookie, reads the client's and checks it (a wrong magic
//!   or major version closes the connection);
//! * once the client's cookie is in, it describes its senders (id 0 `VRPN Control`, then one
//!   per tracker in the order they were first published) and the one message type it sends,
//!   `vrpn_Tracker Pos_Quat` (id 0);
//! * every [`VrpnServer::publish`] then sends one 64-byte Pos_Quat report per body to every
//!   client, all trackers to all clients (the real server does that too: clients filter by
//!   name). A tracker first seen after a client connected is described to it first;
//! * whatever a client sends after its cookie (descriptions, pings) is read and ignored; no UDP
//!   is ever offered.
//!
//! The sockets are non-blocking and the server is polled, so it adds no thread of its own.
//! A client that does not read is buffered up to [`MAX_PENDING`] bytes, then dropped.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::Duration;

use crate::vrpn::{COOKIE_LEN, Encoder, POS_QUAT, PosQuat, check_cookie, server_cookie};

/// Bytes buffered for a client that does not read before it is dropped (about 5 s of 100 Hz
/// reports for 100 bodies).
pub const MAX_PENDING: usize = 4 << 20;

/// Sender 0 of every VRPN server.
const CONTROL: &str = "VRPN Control";
/// The id this server gives `vrpn_Tracker Pos_Quat`.
const POS_QUAT_ID: i32 = 0;

struct Client {
    stream: TcpStream,
    peer: SocketAddr,
    cookie: Vec<u8>,
    /// whether sender 0 and the Pos_Quat type were described
    introduced: bool,
    /// trackers described to this client so far (a prefix of the server's list)
    described: usize,
    encoder: Encoder,
    pending: Vec<u8>,
}

/// Counters of a [`VrpnServer`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServerStats {
    /// connections accepted
    pub accepted: u64,
    /// connections closed (by the peer, an error, a bad cookie or a full buffer)
    pub closed: u64,
    /// Pos_Quat reports queued, summed over clients
    pub reports: u64,
}

/// A polled VRPN tracker server.
pub struct VrpnServer {
    listener: TcpListener,
    trackers: Vec<String>,
    clients: Vec<Client>,
    stats: ServerStats,
    scratch: Vec<u8>,
}

impl std::fmt::Debug for VrpnServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VrpnServer")
            .field("addr", &self.listener.local_addr().ok())
            .field("trackers", &self.trackers)
            .field("clients", &self.clients.len())
            .field("stats", &self.stats)
            .finish()
    }
}

/// Seconds and microseconds of a time since the Unix epoch, as VRPN headers carry them.
fn split(time: Duration) -> (u32, u32) {
    (
        u32::try_from(time.as_secs()).unwrap_or(u32::MAX),
        time.subsec_micros(),
    )
}

impl VrpnServer {
    /// Listen on `addr` (port 0: the OS picks one, see [`VrpnServer::local_addr`]).
    pub fn bind(addr: SocketAddr) -> io::Result<VrpnServer> {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        Ok(VrpnServer {
            listener,
            trackers: Vec::new(),
            clients: Vec::new(),
            stats: ServerStats::default(),
            scratch: vec![0; 4096],
        })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Clients connected now (cookie exchanged or not).
    pub fn clients(&self) -> usize {
        self.clients.len()
    }

    /// Counters so far.
    pub fn stats(&self) -> ServerStats {
        self.stats
    }

    /// Accept new clients, read what clients sent, write what is pending. `now` is the time
    /// since the Unix epoch stamped on descriptions.
    pub fn poll(&mut self, now: Duration) {
        loop {
            match self.listener.accept() {
                Ok((stream, peer)) => {
                    if stream.set_nonblocking(true).is_err() {
                        self.stats.closed += 1;
                        continue;
                    }
                    let _ = stream.set_nodelay(true);
                    self.stats.accepted += 1;
                    self.clients.push(Client {
                        stream,
                        peer,
                        cookie: Vec::with_capacity(COOKIE_LEN),
                        introduced: false,
                        described: 0,
                        encoder: Encoder::new(),
                        pending: server_cookie().to_vec(),
                    });
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                // WouldBlock: nobody waiting; other errors (a connection reset before accept)
                // concern that one peer only.
                Err(_) => break,
            }
        }
        let (secs, usecs) = split(now);
        let mut i = 0;
        while i < self.clients.len() {
            let keep = match self.clients.get_mut(i) {
                Some(c) => service(c, &self.trackers, &mut self.scratch, secs, usecs),
                None => false,
            };
            if keep {
                i += 1;
            } else {
                let c = self.clients.swap_remove(i);
                tracing::debug!(peer = %c.peer, "vrpn client dropped");
                self.stats.closed += 1;
            }
        }
    }

    /// Send one Pos_Quat report per `(tracker, report)` to every client whose cookie is in,
    /// stamped `now` (time since the Unix epoch), then write as much as the sockets take.
    pub fn publish(&mut self, now: Duration, reports: &[(&str, PosQuat)]) {
        for (name, _) in reports {
            if !self.trackers.iter().any(|t| t == name) {
                self.trackers.push((*name).to_string());
            }
        }
        let (secs, usecs) = split(now);
        for c in &mut self.clients {
            if c.cookie.len() < COOKIE_LEN {
                continue;
            }
            describe(c, &self.trackers, secs, usecs);
            for (name, r) in reports {
                let Some(k) = self.trackers.iter().position(|t| t == name) else {
                    continue;
                };
                let sender = i32::try_from(k + 1).unwrap_or(i32::MAX);
                if c.encoder
                    .pos_quat(&mut c.pending, sender, POS_QUAT_ID, r, secs, usecs)
                    .is_ok()
                {
                    self.stats.reports += 1;
                }
            }
        }
        self.poll(now);
    }
}

/// Describe to `c` the trackers it has not heard of yet (and, the first time, sender 0 and the
/// Pos_Quat type).
fn describe(c: &mut Client, trackers: &[String], secs: u32, usecs: u32) {
    if !c.introduced {
        c.introduced = true;
        // Infallible for these short names; a failure would only mean no description.
        let _ = c
            .encoder
            .sender_description(&mut c.pending, 0, CONTROL, secs, usecs);
        let _ = c
            .encoder
            .type_description(&mut c.pending, POS_QUAT_ID, POS_QUAT, secs, usecs);
    }
    for (k, name) in trackers.iter().enumerate().skip(c.described) {
        let id = i32::try_from(k + 1).unwrap_or(i32::MAX);
        let _ = c
            .encoder
            .sender_description(&mut c.pending, id, name, secs, usecs);
    }
    c.described = c.described.max(trackers.len());
}

/// Reads from one client per poll, so a client that floods cannot hold the server.
const MAX_READS: usize = 16;

/// Read from and write to one client; false when it must be dropped.
fn service(c: &mut Client, trackers: &[String], buf: &mut [u8], secs: u32, usecs: u32) -> bool {
    for _ in 0..MAX_READS {
        match c.stream.read(buf) {
            Ok(0) => return false,
            Ok(n) => {
                let got = buf.get(..n).unwrap_or(&[]);
                if c.cookie.len() < COOKIE_LEN {
                    let take = (COOKIE_LEN - c.cookie.len()).min(got.len());
                    c.cookie.extend_from_slice(got.get(..take).unwrap_or(&[]));
                    if c.cookie.len() == COOKIE_LEN {
                        if let Err(e) = check_cookie(&c.cookie) {
                            tracing::warn!(peer = %c.peer, error = %e, "vrpn client with a bad cookie");
                            return false;
                        }
                        describe(c, trackers, secs, usecs);
                    }
                }
                // Anything after the cookie is ignored.
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
            Err(_) => return false,
        }
    }
    while !c.pending.is_empty() {
        match c.stream.write(&c.pending) {
            Ok(0) => return false,
            Ok(n) => {
                c.pending.drain(..n.min(c.pending.len()));
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
            Err(_) => return false,
        }
    }
    c.pending.len() <= MAX_PENDING
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vrpn::{Event, Session, client_cookie};
    use std::net::{Ipv4Addr, Shutdown};
    use std::time::Instant;

    fn server() -> (VrpnServer, SocketAddr) {
        let s = VrpnServer::bind((Ipv4Addr::LOCALHOST, 0).into()).unwrap();
        let a = s.local_addr().unwrap();
        (s, a)
    }

    fn report(x: f64) -> PosQuat {
        PosQuat {
            sensor: 0,
            position: [x, 2.0, 0.5],
            quat: [0.0, 0.0, 0.0, 1.0],
        }
    }

    /// Publish every 10 ms and decode what a raw client receives until `want` reports came.
    fn run_client(s: &mut VrpnServer, mut c: TcpStream, want: usize) -> Vec<Event> {
        c.set_nonblocking(true).unwrap();
        let mut sess = Session::new();
        let mut events = Vec::new();
        let mut buf = [0u8; 4096];
        let start = Instant::now();
        let mut x = 0.0;
        while events
            .iter()
            .filter(|e| matches!(e, Event::Tracker { .. }))
            .count()
            < want
        {
            assert!(start.elapsed() < Duration::from_secs(5), "{events:?}");
            x += 0.01;
            s.publish(
                Duration::from_secs(100),
                &[("cf1", report(x)), ("cf2", report(-x))],
            );
            std::thread::sleep(Duration::from_millis(10));
            while let Ok(n) = c.read(&mut buf) {
                if n == 0 {
                    break;
                }
                sess.feed(&buf[..n]);
            }
            while let Some(e) = sess.poll().unwrap() {
                events.push(e);
            }
        }
        events
    }

    #[test]
    fn a_client_gets_cookie_descriptions_and_reports_of_every_tracker() {
        let (mut s, a) = server();
        let mut c = TcpStream::connect(a).unwrap();
        c.write_all(&client_cookie()).unwrap();
        let events = run_client(&mut s, c, 6);
        let senders: Vec<&str> = events
            .iter()
            .filter_map(|e| match e {
                Event::Sender { name, .. } => Some(name.as_str()),
                _ => None,
            })
            .collect();
        assert_eq!(senders, ["VRPN Control", "cf1", "cf2"]);
        let trackers: Vec<(&str, f64)> = events
            .iter()
            .filter_map(|e| match e {
                Event::Tracker {
                    tracker, report, ..
                } => Some((tracker.as_str(), report.position[0])),
                _ => None,
            })
            .collect();
        assert_eq!(trackers[0].0, "cf1");
        assert_eq!(trackers[1].0, "cf2");
        assert!((trackers[0].1 + trackers[1].1).abs() < 1e-12);
        assert_eq!(s.stats().accepted, 1);
    }

    #[test]
    fn nothing_but_the_cookie_before_the_clients_cookie_and_a_bad_cookie_is_dropped() {
        let (mut s, a) = server();
        let mut c = TcpStream::connect(a).unwrap();
        c.set_read_timeout(Some(Duration::from_millis(300)))
            .unwrap();
        let start = Instant::now();
        while s.clients() == 0 && start.elapsed() < Duration::from_secs(2) {
            s.publish(Duration::ZERO, &[("cf1", report(0.0))]);
            std::thread::sleep(Duration::from_millis(5));
        }
        let mut got = Vec::new();
        let mut buf = [0u8; 256];
        while let Ok(n) = c.read(&mut buf) {
            if n == 0 {
                break;
            }
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, server_cookie(), "only the cookie until ours arrives");
        let mut bad = client_cookie();
        bad[12] = b'6';
        c.write_all(&bad).unwrap();
        let start = Instant::now();
        while s.stats().closed == 0 && start.elapsed() < Duration::from_secs(2) {
            s.poll(Duration::ZERO);
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(s.clients(), 0);
        assert_eq!(s.stats().closed, 1);
    }

    #[test]
    fn a_client_that_leaves_is_forgotten_and_others_keep_streaming() {
        let (mut s, a) = server();
        let gone = TcpStream::connect(a).unwrap();
        let mut stay = TcpStream::connect(a).unwrap();
        stay.write_all(&client_cookie()).unwrap();
        let mut g = gone.try_clone().unwrap();
        g.write_all(&client_cookie()).unwrap();
        gone.shutdown(Shutdown::Both).unwrap();
        drop((gone, g));
        let events = run_client(&mut s, stay, 4);
        assert!(events.iter().any(|e| matches!(e, Event::Tracker { .. })));
        assert_eq!(s.clients(), 1);
    }

    #[test]
    fn the_stations_vrpn_client_reads_the_server() {
        use crate::client::StdClock;
        use crate::client::vrpn::{VrpnConfig, spawn};
        use std::sync::Arc;
        use std::sync::atomic::{AtomicBool, Ordering};
        use streamline_core::pose::PoseSource;

        let (mut s, a) = server();
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let t = std::thread::spawn(move || {
            let mut x = 0.0;
            while !st.load(Ordering::Relaxed) {
                x += 0.001;
                s.publish(
                    Duration::from_secs(1000),
                    &[("cf1", report(x)), ("other", report(9.0))],
                );
                std::thread::sleep(Duration::from_millis(10));
            }
        });
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let got = rt.block_on(async {
            let mut c = VrpnConfig::new(a.to_string());
            c.trackers = vec!["cf1".into()];
            let h = spawn(c, StdClock::shared());
            let start = Instant::now();
            loop {
                if let Some(p) = h.latest("cf1") {
                    if start.elapsed() > Duration::from_millis(300) {
                        break (p, h.bodies());
                    }
                }
                assert!(start.elapsed() < Duration::from_secs(5), "{}", h.status());
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        });
        stop.store(true, Ordering::Relaxed);
        t.join().unwrap();
        assert_eq!(got.1, ["cf1"], "the client keeps only its trackers");
        assert_eq!((got.0.position.y, got.0.position.z), (2.0, 0.5));
        assert!(got.0.position.x > 0.0);
        assert!((got.0.mocap_time_s - 1000.0).abs() < 1e-9);
    }

    #[test]
    fn a_tracker_first_published_later_is_described_before_its_reports() {
        let (mut s, a) = server();
        let mut c = TcpStream::connect(a).unwrap();
        c.write_all(&client_cookie()).unwrap();
        c.set_nonblocking(true).unwrap();
        let mut sess = Session::new();
        let mut events = Vec::new();
        let mut buf = [0u8; 4096];
        let start = Instant::now();
        let mut round = 0;
        while !events
            .iter()
            .any(|e| matches!(e, Event::Tracker { tracker, .. } if tracker == "late"))
        {
            assert!(start.elapsed() < Duration::from_secs(5), "{events:?}");
            round += 1;
            if round < 20 {
                s.publish(Duration::from_secs(1), &[("cf1", report(1.0))]);
            } else {
                s.publish(
                    Duration::from_secs(1),
                    &[("cf1", report(1.0)), ("late", report(7.0))],
                );
            }
            std::thread::sleep(Duration::from_millis(5));
            while let Ok(n) = c.read(&mut buf) {
                if n == 0 {
                    break;
                }
                sess.feed(&buf[..n]);
            }
            while let Some(e) = sess.poll().unwrap() {
                events.push(e);
            }
        }
        let pos = |f: &dyn Fn(&Event) -> bool| events.iter().position(f);
        let cf1_report = pos(&|e| matches!(e, Event::Tracker { tracker, .. } if tracker == "cf1"));
        let late_named = pos(&|e| matches!(e, Event::Sender { name, .. } if name == "late"));
        let late_report =
            pos(&|e| matches!(e, Event::Tracker { tracker, .. } if tracker == "late"));
        assert!(
            cf1_report < late_named,
            "described when first published: {events:?}"
        );
        assert!(late_named < late_report, "{events:?}");
    }
}
