//! Crazyflies over UDP (simulators: `streamline sim serve`, CrazySim) on one OS thread, with
//! the same interface and the same events as a dongle's [`crate::RadioThread`], so that the
//! station cannot tell a UDP Crazyflie from one on the air.
//!
//! UDP has no acks, so the link is judged from what comes back (the convention of
//! [`crate::udp`]: a 1-byte `FF` is answered with `FF` by a Crazyflie that hears it):
//!
//! * a null packet `FF` goes to each Crazyflie every [`LinkConfig::idle_poll_interval`] (at
//!   least ten per [`LinkConfig::link_lost_after`]); its echo is the link's "ack";
//! * the link is [`LinkEvent::Connected`] at the first datagram heard, [`LinkEvent::Lost`]
//!   after [`LinkConfig::link_lost_after`] without one, [`LinkEvent::Recovered`] at the next;
//!   safelink does not exist on UDP (datagrams are already sequenced by the OS per socket);
//! * setpoints are latest-wins slots sent at once; queued (reliable) packets are sent once, in
//!   order (a loopback or LAN socket does not lose them; nothing could resend them without an
//!   ack anyway); broadcasts are sent to every Crazyflie, `repeats` times, as the radio does;
//! * every other valid datagram is a downlink packet, delivered with its link bits cleared;
//!   null-header datagrams (`h & 0xF3 == 0xF3`) are link-internal and never delivered;
//! * [`RadioEvent::Stats`] every [`LinkConfig::stats_window`]: `sent` and `acked` count polls
//!   and their echoes, so `ack_rate` is the fraction of polls answered;
//!   [`RadioEvent::Dongle`] carries the thread's counters (`unicast` = datagrams sent).
//!
//! Shutdown applies every command already in the channel first (broadcasts and queued packets
//! are sent as they are applied), so an emergency stop asked for just before is on the wire
//! before the thread ends; the [`ShutdownReport`] counts the datagrams of broadcasts and queued
//! packets whose send failed.
//!
//! A capture sink records every datagram as a radio packet on channel 0 whose address is
//! `00 00 00` followed by the Crazyflie's UDP port, big-endian (cflib's PCAP format has no UDP
//! medium).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded, select};
use streamline_core::{Clock, Timestamp};
use streamline_crtp::Packet;
use streamline_crtp::link::{LinkConfig, LinkEvent, LinkStats, LinkTotals, LostReason};
use streamline_crtp::pcap::Direction;

use crate::scheduler::{CaptureSink, DongleCounters, LinkId, RadioEvent, SchedulerError};
use crate::thread::{
    COMMAND_CAPACITY, EVENT_CAPACITY, RadioThreadError, ShutdownReport, ThreadEvent, stop_thread,
};
use crate::types::Address;
use crate::udp::{UdpError, UdpLink};
use crate::uri::UdpUri;

/// Datagrams read from one socket per round, so one flooding peer cannot starve the rest.
const MAX_PER_ROUND: usize = 64;
/// Longest sleep between rounds (receiving has no wake-up of its own).
const ROUND: Duration = Duration::from_millis(1);

enum Command {
    AddLink(LinkId, Box<UdpLink>, LinkConfig),
    Queue(LinkId, Packet),
    Broadcast(Vec<Packet>, u8),
    Shutdown,
}

type Slots = Arc<Mutex<HashMap<LinkId, Packet>>>;

/// Why a UDP link could not be added.
#[derive(Debug, thiserror::Error)]
pub enum UdpThreadError {
    /// The URI did not resolve or the socket could not be opened.
    #[error(transparent)]
    Udp(#[from] UdpError),
    /// The thread is busy or gone.
    #[error(transparent)]
    Thread(#[from] RadioThreadError),
}

/// Handle to the thread serving every UDP Crazyflie; dropping it shuts the thread down.
pub struct UdpThread {
    commands: Sender<Command>,
    wake: Sender<()>,
    events: Receiver<ThreadEvent>,
    slots: Slots,
    join: Option<JoinHandle<()>>,
    report: Receiver<ShutdownReport>,
}

impl UdpThread {
    /// Start the thread, timed by `clock`, recording into `capture` if given.
    pub fn spawn(
        clock: Arc<dyn Clock>,
        capture: Option<Box<dyn CaptureSink>>,
    ) -> std::io::Result<UdpThread> {
        let (commands, command_rx) = bounded(COMMAND_CAPACITY);
        let (wake, wake_rx) = bounded(1);
        let (event_tx, events) = bounded(EVENT_CAPACITY);
        let slots: Slots = Arc::default();
        let now = clock.now();
        let (report_tx, report) = bounded(1);
        let worker = Worker {
            clock,
            commands: command_rx,
            wake: wake_rx,
            events: event_tx,
            slots: Arc::clone(&slots),
            links: Vec::new(),
            capture,
            counters: DongleCounters::default(),
            next_stats: now + Duration::from_secs(1),
            stats_period: Duration::from_secs(1),
            unsent: ShutdownReport::default(),
        };
        let join = std::thread::Builder::new()
            .name("streamline-udp".into())
            .spawn(move || {
                let r = worker.run();
                let _ = report_tx.send(r);
            })?;
        Ok(UdpThread {
            commands,
            wake,
            events,
            slots,
            join: Some(join),
            report,
        })
    }

    /// Open a socket to the Crazyflie at `uri` and serve it as `id`. Resolving or opening the
    /// socket fails here, on the caller's thread; nothing is sent yet.
    pub fn add_link(
        &self,
        id: LinkId,
        uri: &UdpUri,
        config: LinkConfig,
    ) -> Result<(), UdpThreadError> {
        let link = UdpLink::connect(uri)?;
        Ok(self.send(Command::AddLink(id, Box::new(link), config))?)
    }

    /// Replace `id`'s pending setpoint; never blocks.
    pub fn set_setpoint(&self, id: LinkId, packet: Packet) {
        self.slots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, packet);
        let _ = self.wake.try_send(());
    }

    /// Send a packet to `id` once, after those queued before it.
    pub fn queue(&self, id: LinkId, packet: Packet) -> Result<(), RadioThreadError> {
        self.send(Command::Queue(id, packet))
    }

    /// Send `packets` to every Crazyflie, `repeats` times each.
    pub fn broadcast(&self, packets: Vec<Packet>, repeats: u8) -> Result<(), RadioThreadError> {
        self.send(Command::Broadcast(packets, repeats))
    }

    /// The events the thread reports.
    pub fn events(&self) -> &Receiver<ThreadEvent> {
        &self.events
    }

    /// Stop the thread once every command sent before is applied, and wait for it, at most
    /// [`crate::thread::SHUTDOWN_WAIT`]. The report says which sends failed.
    pub fn shutdown(mut self) -> ShutdownReport {
        self.stop()
    }

    fn stop(&mut self) -> ShutdownReport {
        let Some(join) = self.join.take() else {
            return ShutdownReport::default();
        };
        stop_thread(&self.commands, Command::Shutdown, &self.report, join, "UDP")
    }

    fn send(&self, c: Command) -> Result<(), RadioThreadError> {
        match self.commands.try_send(c) {
            Ok(()) => {
                let _ = self.wake.try_send(());
                Ok(())
            }
            Err(TrySendError::Full(_)) => Err(RadioThreadError::Busy),
            Err(TrySendError::Disconnected(_)) => Err(RadioThreadError::Stopped),
        }
    }
}

impl Drop for UdpThread {
    fn drop(&mut self) {
        self.stop();
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Connecting,
    Connected,
    Lost { since: Timestamp },
}

struct Entry {
    id: LinkId,
    link: UdpLink,
    config: LinkConfig,
    address: Address,
    state: State,
    last_heard: Timestamp,
    next_poll: Timestamp,
    poll_every: Duration,
    /// polls sent and echoes heard since the last statistics
    polls: u32,
    echoes: u32,
    downlink_packets: u32,
    downlink_bytes: u32,
    quiet_polls: u32,
    totals: LinkTotals,
}

struct Worker {
    clock: Arc<dyn Clock>,
    commands: Receiver<Command>,
    wake: Receiver<()>,
    events: Sender<ThreadEvent>,
    slots: Slots,
    links: Vec<Entry>,
    capture: Option<Box<dyn CaptureSink>>,
    counters: DongleCounters,
    next_stats: Timestamp,
    stats_period: Duration,
    /// Broadcast and queued datagrams whose send failed, for the shutdown report.
    unsent: ShutdownReport,
}

impl Worker {
    fn run(mut self) -> ShutdownReport {
        loop {
            while let Ok(c) = self.commands.try_recv() {
                if self.handle(c) {
                    return self.finish();
                }
            }
            let now = self.clock.now();
            self.take_setpoints(now);
            self.polls(now);
            self.receive();
            let now = self.clock.now();
            self.check_lost(now);
            if now >= self.next_stats {
                self.next_stats = now + self.stats_period;
                self.stats(now);
            }
            select! {
                recv(self.commands) -> c => match c {
                    Ok(c) => if self.handle(c) {
                        return self.finish();
                    },
                    Err(_) => return self.finish(),
                },
                recv(self.wake) -> _ => {},
                default(ROUND) => {},
            }
        }
    }

    /// The thread ends: whatever is still in the channel is applied first (nothing should be,
    /// the request to stop comes last), then the report.
    fn finish(mut self) -> ShutdownReport {
        while let Ok(c) = self.commands.try_recv() {
            self.handle(c);
        }
        self.emit(ThreadEvent::Stopped(None));
        std::mem::take(&mut self.unsent)
    }

    fn unsent_reliable(&mut self, i: usize) {
        let Some(id) = self.links.get(i).map(|e| e.id) else {
            return;
        };
        match self
            .unsent
            .reliable_unsent
            .iter_mut()
            .find(|(l, _)| *l == id)
        {
            Some((_, n)) => *n += 1,
            None => self.unsent.reliable_unsent.push((id, 1)),
        }
    }

    /// Apply one command; true means shut down.
    fn handle(&mut self, c: Command) -> bool {
        let now = self.clock.now();
        match c {
            Command::Shutdown => return true,
            Command::AddLink(id, link, config) => {
                if self.links.iter().any(|e| e.id == id) {
                    self.emit(ThreadEvent::Refused(SchedulerError::DuplicateLink(id)));
                    return false;
                }
                let port = link.peer_addr().port().to_be_bytes();
                // Ten polls per loss window at least, so that one lost echo is no loss.
                let poll_every = config
                    .idle_poll_interval
                    .min(config.link_lost_after / 10)
                    .max(Duration::from_millis(1));
                self.stats_period = config.stats_window.max(Duration::from_millis(100));
                // A first window with no echo yet would read as a dead link.
                self.next_stats = self.next_stats.max(now + self.stats_period);
                self.links.push(Entry {
                    id,
                    link: *link,
                    config,
                    address: Address([0, 0, 0, port[0], port[1]]),
                    state: State::Connecting,
                    last_heard: now,
                    next_poll: now,
                    poll_every,
                    polls: 0,
                    echoes: 0,
                    downlink_packets: 0,
                    downlink_bytes: 0,
                    quiet_polls: 0,
                    totals: LinkTotals::default(),
                });
            }
            Command::Queue(id, p) => match self.links.iter().position(|e| e.id == id) {
                Some(i) => {
                    if !self.send(i, &p, now) {
                        self.unsent_reliable(i);
                    }
                }
                None => self.emit(ThreadEvent::Refused(SchedulerError::UnknownLink(id))),
            },
            Command::Broadcast(packets, repeats) => {
                for i in 0..self.links.len() {
                    for p in &packets {
                        for _ in 0..repeats.max(1) {
                            if self.send(i, p, now) {
                                self.counters.broadcast += 1;
                            } else {
                                self.unsent.broadcasts_unsent += 1;
                            }
                        }
                    }
                }
                self.counters.broadcast_transfers += 1;
            }
        }
        false
    }

    fn take_setpoints(&mut self, now: Timestamp) {
        let taken: Vec<(LinkId, Packet)> = {
            let mut slots = self.slots.lock().unwrap_or_else(|e| e.into_inner());
            if slots.is_empty() {
                return;
            }
            let mut t: Vec<_> = slots.drain().collect();
            t.sort_unstable_by_key(|&(id, _)| id);
            t
        };
        for (id, p) in taken {
            match self.links.iter().position(|e| e.id == id) {
                Some(i) => {
                    self.send(i, &p, now);
                    self.counters.setpoints += 1;
                }
                None => self.emit(ThreadEvent::Refused(SchedulerError::UnknownLink(id))),
            }
        }
    }

    fn polls(&mut self, now: Timestamp) {
        for i in 0..self.links.len() {
            let due = self.links.get(i).is_some_and(|e| now >= e.next_poll);
            if due {
                self.send(i, &Packet::NULL, now);
                self.counters.polls += 1;
                if let Some(e) = self.links.get_mut(i) {
                    e.polls += 1;
                    e.quiet_polls = e.quiet_polls.saturating_add(1);
                    e.next_poll = now + e.poll_every;
                }
            }
        }
    }

    /// One datagram to link `i`; a send failure is reported, never fatal (the simulator may
    /// not be up yet, or may come back). True when the datagram was handed to the OS.
    fn send(&mut self, i: usize, p: &Packet, now: Timestamp) -> bool {
        let Some(e) = self.links.get_mut(i) else {
            return false;
        };
        if let Some(c) = self.capture.as_mut() {
            c.record(now, Direction::Uplink, 0, e.address, &p.to_vec());
        }
        self.counters.unicast += 1;
        e.totals.sent += 1;
        if let Err(err) = e.link.send(p) {
            let id = e.id;
            self.counters.usb_errors += 1;
            self.emit(ThreadEvent::Radio(RadioEvent::TransferError {
                id: Some(id),
                at: now,
                error: err.to_string(),
            }));
            return false;
        }
        true
    }

    fn receive(&mut self) {
        let mut out = Vec::new();
        for e in &mut self.links {
            for _ in 0..MAX_PER_ROUND {
                let p = match e.link.recv_timeout(Duration::ZERO) {
                    Ok(Some(p)) => p,
                    // Nothing queued, or an ICMP "port unreachable" (nothing listening yet):
                    // both are silence, which the loss rule judges.
                    Ok(None) | Err(_) => break,
                };
                let at = self.clock.now();
                if let Some(c) = self.capture.as_mut() {
                    c.record(at, Direction::Downlink, 0, e.address, &p.to_vec());
                }
                heard(e, at, &mut out);
                if p.header().is_null() {
                    e.echoes += 1;
                    self.counters.acked += 1;
                    e.totals.acked += 1;
                    continue;
                }
                let Ok(clean) = Packet::with_header(p.header().with_link_bits(0), p.data()) else {
                    continue;
                };
                e.downlink_packets += 1;
                e.downlink_bytes += 1 + p.data().len() as u32;
                e.totals.downlink_packets += 1;
                e.totals.downlink_bytes += 1 + p.data().len() as u64;
                e.quiet_polls = 0;
                out.push(RadioEvent::Downlink {
                    id: e.id,
                    at,
                    packet: clean,
                });
            }
        }
        for ev in out {
            self.emit(ThreadEvent::Radio(ev));
        }
    }

    fn check_lost(&mut self, now: Timestamp) {
        let mut out = Vec::new();
        for e in &mut self.links {
            let silent = now.saturating_since(e.last_heard);
            if matches!(e.state, State::Connected | State::Connecting)
                && silent >= e.config.link_lost_after
                && e.totals.sent > 0
            {
                // A link that never answered stays connecting (as on the radio, where it is
                // lost too): report it lost once so the station learns of the silence.
                e.state = State::Lost {
                    since: e.last_heard,
                };
                out.push(RadioEvent::Link {
                    id: e.id,
                    event: LinkEvent::Lost {
                        since: e.last_heard,
                        detected_at: now,
                        reason: LostReason::Silence(e.config.link_lost_after),
                    },
                });
            }
        }
        for ev in out {
            self.emit(ThreadEvent::Radio(ev));
        }
    }

    fn stats(&mut self, now: Timestamp) {
        let mut out = Vec::new();
        for e in &mut self.links {
            let ratio = |n: u32, d: u32| (d > 0).then(|| f64::from(n.min(d)) / f64::from(d));
            let stats = LinkStats {
                window: self.stats_period,
                sent: e.polls,
                acked: e.echoes.min(e.polls),
                ack_rate: ratio(e.echoes, e.polls),
                retries_mean: None,
                retries_max: 0,
                retries_histogram: [0; streamline_crtp::link::RETRY_BUCKETS],
                power_detector_ratio: None,
                rssi_last_dbm: None,
                rssi_mean_dbm: None,
                latency: None,
                downlink_packets: e.downlink_packets,
                downlink_bytes: e.downlink_bytes,
                consecutive_failures: e.quiet_polls,
                totals: e.totals,
            };
            e.polls = 0;
            e.echoes = 0;
            e.downlink_packets = 0;
            e.downlink_bytes = 0;
            out.push(RadioEvent::Stats {
                id: e.id,
                at: now,
                stats: Box::new(stats),
            });
        }
        out.push(RadioEvent::Dongle {
            at: now,
            counters: self.counters,
        });
        for ev in out {
            self.emit(ThreadEvent::Radio(ev));
        }
    }

    fn emit(&self, e: ThreadEvent) {
        let _ = self.events.try_send(e);
    }
}

/// A datagram from `e` arrived at `at`: connect or recover the link.
fn heard(e: &mut Entry, at: Timestamp, out: &mut Vec<RadioEvent>) {
    e.last_heard = at;
    match e.state {
        State::Connected => {}
        State::Connecting => {
            e.state = State::Connected;
            out.push(RadioEvent::Link {
                id: e.id,
                event: LinkEvent::Connected { safelink: false },
            });
        }
        State::Lost { since } => {
            e.state = State::Connected;
            out.push(RadioEvent::Link {
                id: e.id,
                event: LinkEvent::Recovered {
                    at,
                    silent_for: at.saturating_since(since),
                },
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::MonotonicClock;
    use std::net::{Ipv4Addr, UdpSocket};
    use std::time::Instant;

    fn crazyflie() -> (UdpSocket, UdpUri) {
        let sock = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let a = sock.local_addr().unwrap();
        (sock, UdpUri::from_ip(a.ip(), a.port()).unwrap())
    }

    fn config() -> LinkConfig {
        LinkConfig {
            link_lost_after: Duration::from_millis(200),
            stats_window: Duration::from_millis(100),
            ..LinkConfig::default()
        }
    }

    /// Events until `until` holds or 3 s pass, answering polls while `echo` says so.
    fn pump(
        t: &UdpThread,
        cf: &UdpSocket,
        echo: &dyn Fn() -> bool,
        got: &mut Vec<Vec<u8>>,
        events: &mut Vec<RadioEvent>,
        until: &dyn Fn(&[RadioEvent]) -> bool,
    ) -> Option<std::net::SocketAddr> {
        let start = Instant::now();
        let mut buf = [0u8; 64];
        let mut station = None;
        while !until(events) || station.is_none() {
            assert!(start.elapsed() < Duration::from_secs(3), "{events:?}");
            if let Ok((n, from)) = cf.recv_from(&mut buf) {
                station = Some(from);
                got.push(buf[..n].to_vec());
                if buf[..n] == [0xFF] && echo() {
                    cf.send_to(&[0xFF], from).unwrap();
                }
            }
            while let Ok(ThreadEvent::Radio(e)) = t.events().try_recv() {
                events.push(e);
            }
        }
        station
    }

    fn has(events: &[RadioEvent], f: impl Fn(&LinkEvent) -> bool) -> bool {
        events
            .iter()
            .any(|e| matches!(e, RadioEvent::Link { event, .. } if f(event)))
    }

    #[test]
    fn connects_on_the_first_echo_delivers_downlink_and_sends_every_uplink_class() {
        let (cf, uri) = crazyflie();
        let t = UdpThread::spawn(Arc::new(MonotonicClock::new()), None).unwrap();
        t.add_link(7, &uri, config()).unwrap();
        let (mut got, mut ev) = (Vec::new(), Vec::new());
        let from = pump(&t, &cf, &|| true, &mut got, &mut ev, &|e| {
            has(e, |l| matches!(l, LinkEvent::Connected { safelink: false }))
        })
        .unwrap();
        assert_eq!(got[0], [0xFF], "a poll first");

        let sp = Packet::new(2, 0, &[1, 2]).unwrap();
        t.set_setpoint(7, Packet::new(2, 0, &[9]).unwrap());
        t.set_setpoint(7, sp);
        let q = Packet::new(5, 0, &[3]).unwrap();
        t.queue(7, q).unwrap();
        t.broadcast(vec![Packet::new(6, 2, &[4]).unwrap()], 2)
            .unwrap();
        let start = got.len();
        pump(&t, &cf, &|| true, &mut got, &mut ev, &|_| true);
        let deadline = Instant::now() + Duration::from_millis(300);
        let mut buf = [0u8; 64];
        while Instant::now() < deadline {
            if let Ok((n, from)) = cf.recv_from(&mut buf) {
                got.push(buf[..n].to_vec());
                if buf[..n] == [0xFF] {
                    cf.send_to(&[0xFF], from).unwrap();
                }
            }
        }
        let uplink: Vec<&Vec<u8>> = got[start..].iter().filter(|d| **d != [0xFF]).collect();
        assert!(uplink.contains(&&sp.to_vec()), "latest setpoint");
        assert!(
            !uplink.contains(&&vec![0x7C, 9]),
            "superseded setpoint never sent"
        );
        assert_eq!(uplink.iter().filter(|d| ***d == q.to_vec()).count(), 1);
        let b = Packet::new(6, 2, &[4]).unwrap().to_vec();
        assert_eq!(uplink.iter().filter(|d| ***d == b).count(), 2, "repeats");

        // Downlink: delivered with link bits cleared; null-header datagrams are not.
        cf.send_to(&[0x0C | 0b1100, b'h', b'i'], from).unwrap();
        cf.send_to(&[0xF3], from).unwrap();
        pump(&t, &cf, &|| true, &mut got, &mut ev, &|e| {
            e.iter().any(|e| matches!(e, RadioEvent::Downlink { .. }))
        });
        let downs: Vec<&Packet> = ev
            .iter()
            .filter_map(|e| match e {
                RadioEvent::Downlink { id: 7, packet, .. } => Some(packet),
                _ => None,
            })
            .collect();
        assert_eq!(downs.len(), 1);
        assert_eq!(
            (downs[0].header().link_bits(), downs[0].data()),
            (0, &b"hi"[..])
        );
        pump(&t, &cf, &|| true, &mut got, &mut ev, &|e| {
            e.iter().any(
                |e| matches!(e, RadioEvent::Stats { stats, .. } if stats.ack_rate == Some(1.0)),
            )
        });
        t.shutdown();
    }

    #[test]
    fn a_broadcast_and_a_queued_packet_just_before_shutdown_are_sent_and_reported_clean() {
        let cfs: Vec<(UdpSocket, UdpUri)> = (0..3).map(|_| crazyflie()).collect();
        for _ in 0..10 {
            let t = UdpThread::spawn(Arc::new(MonotonicClock::new()), None).unwrap();
            for (i, (_, uri)) in cfs.iter().enumerate() {
                t.add_link(i as LinkId, uri, config()).unwrap();
            }
            let stop = Packet::new(6, 1, &[3]).unwrap();
            t.broadcast(vec![stop], 4).unwrap();
            for i in 0..cfs.len() {
                t.queue(i as LinkId, stop).unwrap();
            }
            let report = t.shutdown();
            assert!(report.is_clean(), "{report}");
            for (cf, _) in &cfs {
                let mut buf = [0u8; 64];
                let mut stops = 0;
                while let Ok(n) = cf.recv(&mut buf) {
                    stops += usize::from(buf[..n] == stop.to_vec()[..]);
                }
                assert_eq!(stops, 5, "four repeats and the queued copy");
            }
        }
    }

    #[test]
    fn silence_is_a_lost_link_and_the_next_echo_a_recovery() {
        let (cf, uri) = crazyflie();
        let t = UdpThread::spawn(Arc::new(MonotonicClock::new()), None).unwrap();
        t.add_link(1, &uri, config()).unwrap();
        let answering = std::cell::Cell::new(true);
        let echo = || answering.get();
        let (mut got, mut ev) = (Vec::new(), Vec::new());
        pump(&t, &cf, &echo, &mut got, &mut ev, &|e| {
            has(e, |l| matches!(l, LinkEvent::Connected { .. }))
        });
        answering.set(false);
        let quiet = Instant::now();
        pump(&t, &cf, &echo, &mut got, &mut ev, &|e| {
            has(e, |l| matches!(l, LinkEvent::Lost { .. }))
        });
        assert!(
            quiet.elapsed() >= Duration::from_millis(150),
            "not before the window"
        );
        answering.set(true);
        pump(&t, &cf, &echo, &mut got, &mut ev, &|e| {
            has(e, |l| matches!(l, LinkEvent::Recovered { .. }))
        });
        // Polls kept going while silent: about one per 20 ms (the loss window over ten).
        assert!(got.len() > 10, "{}", got.len());
    }

    #[test]
    fn nothing_listening_is_silence_not_a_crash() {
        let port = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0))
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let uri = UdpUri::from_ip(Ipv4Addr::LOCALHOST.into(), port).unwrap();
        let t = UdpThread::spawn(Arc::new(MonotonicClock::new()), None).unwrap();
        t.add_link(3, &uri, config()).unwrap();
        let start = Instant::now();
        let mut lost = false;
        while !lost && start.elapsed() < Duration::from_secs(3) {
            while let Ok(e) = t.events().try_recv() {
                lost |= matches!(
                    e,
                    ThreadEvent::Radio(RadioEvent::Link {
                        id: 3,
                        event: LinkEvent::Lost { .. }
                    })
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(lost);
        assert_eq!(t.queue(99, Packet::NULL), Ok(()));
        let start = Instant::now();
        let mut refused = false;
        while !refused && start.elapsed() < Duration::from_secs(2) {
            refused = matches!(
                t.events().try_recv(),
                Ok(ThreadEvent::Refused(SchedulerError::UnknownLink(99)))
            );
        }
        assert!(refused);
    }
}
