//! Air-time scheduling for one dongle, without threads.
//!
//! [`RadioScheduler`] owns a [`Crazyradio`] and one [`Link`] per Crazyflie it serves. Each
//! radio tick (10 ms by default) it sends, in this order:
//!
//! 1. the broadcasts queued since the last tick (packed external positions, swarm-wide
//!    high-level commands), each repeated as asked, two per USB transfer where the dongle can;
//! 2. one setpoint per Crazyflie that has a fresh one: setpoints are latest-wins, so a setpoint
//!    replaced before it went out is dropped, never sent stale behind the fresh one;
//! 3. background traffic in the time left: reliable packets (param, log, high-level commands)
//!    and null-packet polling, round robin across Crazyflies, as each link's polling schedule
//!    asks.
//!
//! A setpoint that arrives during the background phase goes out before the next background
//! packet. The scheduler re-reads the clock after every transfer, since every transfer takes
//! real time on a dongle (and, in a dry run, the time the emulated dongle is configured for).
//! It is driven either by [`crate::thread::RadioThread`] (real time) or directly by a
//! deterministic harness (virtual time).

use std::collections::VecDeque;
use std::time::Duration;

use streamline_core::{Clock, Timestamp};
use streamline_crtp::Packet;
use streamline_crtp::link::{AckInfo, Link, LinkConfig, LinkEvent, LinkStats, QueueFull};
use streamline_crtp::pcap::{Direction, Medium, PcapRecord};
use thiserror::Error;

use crate::crazyradio::{Crazyradio, InlineMode, RadioError, Target};
use crate::types::{Address, DataRate};
use crate::usb::{UsbBackend, UsbError};

/// Receives every packet the scheduler puts on the air or takes off it, for a capture file.
///
/// Uplink packets are recorded as sent (link bits included, each retransmission by the host
/// once more), broadcasts once per repeat with the broadcast address, and downlink packets as
/// the raw ack payload whenever it is not empty.
pub trait CaptureSink: Send {
    /// One packet on `channel` to or from `address`; `bytes` is the CRTP packet, header first.
    fn record(
        &mut self,
        at: Timestamp,
        direction: Direction,
        channel: u8,
        address: Address,
        bytes: &[u8],
    );
}

/// Hands capture records to another thread (the one writing the file), never blocking: when
/// the channel is full the record is dropped and counted.
#[derive(Debug)]
pub struct ChannelCapture {
    tx: crossbeam_channel::Sender<PcapRecord>,
    device: u8,
    dropped: u64,
}

impl ChannelCapture {
    /// Records for dongle number `device` go to `tx`.
    pub fn new(tx: crossbeam_channel::Sender<PcapRecord>, device: u8) -> Self {
        ChannelCapture {
            tx,
            device,
            dropped: 0,
        }
    }

    /// Records dropped because the channel was full.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

impl CaptureSink for ChannelCapture {
    fn record(
        &mut self,
        at: Timestamp,
        direction: Direction,
        channel: u8,
        address: Address,
        bytes: &[u8],
    ) {
        let r = PcapRecord {
            timestamp: at,
            direction,
            medium: Medium::Radio {
                address: address.0,
                channel,
            },
            device: self.device,
            data: bytes.to_vec(),
        };
        if self.tx.try_send(r).is_err() {
            self.dropped += 1;
        }
    }
}

/// Identifies one Crazyflie served by a scheduler (the station's agent index, for example).
pub type LinkId = u32;

/// Scheduler settings.
#[derive(Debug, Clone)]
pub struct SchedulerConfig {
    /// Radio tick period (broadcasts and setpoints go out once per tick); default 10 ms.
    pub tick: Duration,
    /// How often per-link statistics are emitted as [`RadioEvent::Stats`]; default 1 s.
    pub stats_period: Duration,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        SchedulerConfig {
            tick: Duration::from_millis(10),
            stats_period: Duration::from_secs(1),
        }
    }
}

/// What the scheduler reports.
#[derive(Debug, Clone, PartialEq)]
pub enum RadioEvent {
    /// A new downlink packet from a Crazyflie (link bits cleared).
    Downlink {
        /// which Crazyflie
        id: LinkId,
        /// when its ack arrived
        at: Timestamp,
        /// the packet
        packet: Packet,
    },
    /// A link changed state (connected, lost, recovered, safelink on or off).
    Link {
        /// which Crazyflie
        id: LinkId,
        /// what happened
        event: LinkEvent,
    },
    /// Periodic statistics of one link.
    Stats {
        /// which Crazyflie
        id: LinkId,
        /// end of the statistics window
        at: Timestamp,
        /// the figures
        stats: Box<LinkStats>,
    },
    /// Periodic counters of the dongle itself.
    Dongle {
        /// end of the period
        at: Timestamp,
        /// the counters since the scheduler started
        counters: DongleCounters,
    },
    /// A USB transfer failed; the packet was treated as not acked.
    TransferError {
        /// which Crazyflie, `None` for a broadcast
        id: Option<LinkId>,
        /// when
        at: Timestamp,
        /// the driver's message
        error: String,
    },
}

/// Totals of the traffic one dongle carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DongleCounters {
    /// Unicast packets sent (each attempt counts).
    pub unicast: u64,
    /// Unicast packets acked.
    pub acked: u64,
    /// Broadcast radio packets sent (each repeat counts).
    pub broadcast: u64,
    /// Broadcast radio packets (each repeat counts) that were asked for and did not go on
    /// the air because their USB transfer failed.
    pub broadcast_failed: u64,
    /// USB transfers carrying broadcasts.
    pub broadcast_transfers: u64,
    /// Setpoints sent.
    pub setpoints: u64,
    /// Setpoints replaced by a newer one before they went out.
    pub setpoints_dropped: u64,
    /// Null packets (polls) sent.
    pub polls: u64,
    /// Failed USB transfers.
    pub usb_errors: u64,
    /// Radio ticks that started late by more than one tick period.
    pub late_ticks: u64,
}

/// Errors from the scheduler's API.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum SchedulerError {
    /// No link with this id.
    #[error("no link with id {0} on this dongle")]
    UnknownLink(LinkId),
    /// A link with this id exists already.
    #[error("a link with id {0} exists already on this dongle")]
    DuplicateLink(LinkId),
    /// The link's reliable queue is full.
    #[error("the reliable queue of link {0} is full")]
    QueueFull(LinkId),
    /// The dongle is gone or failed in a way that stops all traffic.
    #[error("the dongle failed: {0}")]
    Dongle(String),
}

struct Entry {
    id: LinkId,
    target: Target,
    link: Link,
    fresh: bool,
}

struct Broadcast {
    channel: u8,
    rate: DataRate,
    packets: Vec<Packet>,
    repeats: u8,
}

/// The air-time scheduler of one dongle.
pub struct RadioScheduler<B: UsbBackend> {
    radio: Crazyradio<B>,
    config: SchedulerConfig,
    links: Vec<Entry>,
    broadcasts: VecDeque<Broadcast>,
    next_tick: Timestamp,
    next_stats: Timestamp,
    rr: usize,
    counters: DongleCounters,
    capture: Option<Box<dyn CaptureSink>>,
}

impl<B: UsbBackend> RadioScheduler<B> {
    /// A scheduler driving `radio`, first tick at `now`.
    ///
    /// On a Crazyradio 2.0 whose firmware has inline mode it is switched on (with RSSI where
    /// available): settings then travel with each packet instead of costing a control
    /// request per change of Crazyflie, which roughly triples the packet rate.
    pub fn new(mut radio: Crazyradio<B>, config: SchedulerConfig, now: Timestamp) -> Self {
        let f = radio.features();
        let mode = if f.inline_rssi {
            InlineMode::OnWithRssi
        } else {
            InlineMode::On
        };
        if f.inline_mode && radio.set_inline_mode(mode).is_err() {
            // Stalled despite the version: carry on with control requests.
            tracing::warn!("Crazyradio 2.0 refused inline mode; using control requests");
        }
        let next_stats = now + config.stats_period;
        RadioScheduler {
            radio,
            config,
            links: Vec::new(),
            broadcasts: VecDeque::new(),
            next_tick: now,
            next_stats,
            rr: 0,
            counters: DongleCounters::default(),
            capture: None,
        }
    }

    /// The driver, for settings and firmware facts.
    pub fn radio(&self) -> &Crazyradio<B> {
        &self.radio
    }

    /// The driver, mutably (e.g. to change power between flights).
    pub fn radio_mut(&mut self) -> &mut Crazyradio<B> {
        &mut self.radio
    }

    /// Record every packet from now on into `sink` (replacing any previous one).
    pub fn set_capture(&mut self, sink: Box<dyn CaptureSink>) {
        self.capture = Some(sink);
    }

    /// Traffic totals so far.
    pub fn counters(&self) -> DongleCounters {
        self.counters
    }

    /// Ids of the links served, in the order they were added.
    pub fn link_ids(&self) -> impl Iterator<Item = LinkId> + '_ {
        self.links.iter().map(|e| e.id)
    }

    /// The link state machine of `id`.
    pub fn link(&self, id: LinkId) -> Option<&Link> {
        self.links.iter().find(|e| e.id == id).map(|e| &e.link)
    }

    /// Serve a Crazyflie at `target` from now on.
    pub fn add_link(
        &mut self,
        id: LinkId,
        target: Target,
        config: LinkConfig,
        now: Timestamp,
    ) -> Result<(), SchedulerError> {
        if self.links.iter().any(|e| e.id == id) {
            return Err(SchedulerError::DuplicateLink(id));
        }
        self.links.push(Entry {
            id,
            target,
            link: Link::new(config, now),
            fresh: false,
        });
        Ok(())
    }

    /// Stop serving `id`; returns its link for inspection.
    pub fn remove_link(&mut self, id: LinkId) -> Result<Link, SchedulerError> {
        let i = self.index(id)?;
        Ok(self.links.remove(i).link)
    }

    /// Replace `id`'s pending setpoint (latest wins).
    pub fn set_setpoint(&mut self, id: LinkId, packet: Packet) -> Result<(), SchedulerError> {
        let i = self.index(id)?;
        let e = &mut self.links[i];
        if e.link.pending_setpoint().is_some() {
            self.counters.setpoints_dropped += 1;
        }
        e.link.set_setpoint(packet);
        e.fresh = true;
        Ok(())
    }

    /// Queue a packet that must arrive (resent until acked).
    pub fn queue(&mut self, id: LinkId, packet: Packet) -> Result<(), SchedulerError> {
        let i = self.index(id)?;
        self.links[i]
            .link
            .queue(packet)
            .map_err(|QueueFull(_)| SchedulerError::QueueFull(id))
    }

    /// Send `packets` to every Crazyflie on `channel`/`rate` at the next tick, each `repeats`
    /// times (at least once), without acks.
    pub fn broadcast(&mut self, channel: u8, rate: DataRate, packets: Vec<Packet>, repeats: u8) {
        self.broadcasts.push_back(Broadcast {
            channel,
            rate,
            packets,
            repeats: repeats.max(1),
        });
    }

    /// Do the work that is due, appending what happened to `events`. Returns when to call
    /// again: a time not after `clock.now()` means there is more work now.
    ///
    /// Only a failure of the dongle itself (gone, or answering garbage) is an error; a failed
    /// transfer to one Crazyflie counts as a lost packet and is reported as an event.
    pub fn step(
        &mut self,
        clock: &dyn Clock,
        events: &mut Vec<RadioEvent>,
    ) -> Result<Timestamp, SchedulerError> {
        let now = clock.now();
        if now >= self.next_tick {
            if now.saturating_since(self.next_tick) > self.config.tick {
                self.counters.late_ticks += 1;
                self.next_tick = now;
            }
            self.next_tick += self.config.tick;
            self.send_broadcasts(clock, events)?;
            for i in 0..self.links.len() {
                self.send_setpoint(i, clock, events)?;
            }
        }
        // One round of background traffic; fresh setpoints jump the queue.
        let n = self.links.len();
        let mut sent_any = false;
        for k in 0..n {
            let i = (self.rr + k) % n;
            if self.links[i].fresh {
                sent_any |= self.send_setpoint(i, clock, events)?;
            }
            let now = clock.now();
            if let Some(p) = self.links[i].link.poll_background(now) {
                self.transact(i, p, clock, events)?;
                sent_any = true;
            }
        }
        if n > 0 {
            self.rr = (self.rr + 1) % n;
        }
        let now = clock.now();
        for e in &mut self.links {
            e.link.tick(now);
            while let Some(event) = e.link.poll_event() {
                events.push(RadioEvent::Link { id: e.id, event });
            }
        }
        if now >= self.next_stats {
            self.next_stats = now + self.config.stats_period;
            for e in &self.links {
                events.push(RadioEvent::Stats {
                    id: e.id,
                    at: now,
                    stats: Box::new(e.link.stats(now)),
                });
            }
            events.push(RadioEvent::Dongle {
                at: now,
                counters: self.counters,
            });
        }
        if sent_any {
            return Ok(now);
        }
        let mut wake = self.next_tick.min(self.next_stats);
        for e in &self.links {
            if let Some(d) = e.link.next_deadline() {
                wake = wake.min(d);
            }
        }
        Ok(wake)
    }

    fn index(&self, id: LinkId) -> Result<usize, SchedulerError> {
        self.links
            .iter()
            .position(|e| e.id == id)
            .ok_or(SchedulerError::UnknownLink(id))
    }

    fn send_setpoint(
        &mut self,
        i: usize,
        clock: &dyn Clock,
        events: &mut Vec<RadioEvent>,
    ) -> Result<bool, SchedulerError> {
        let now = clock.now();
        let e = &mut self.links[i];
        e.fresh = false;
        match e.link.poll_setpoint(now) {
            Some(p) => {
                self.counters.setpoints += 1;
                self.transact(i, p, clock, events)?;
                Ok(true)
            }
            None => {
                // Deferred (handshake, resend owed): the link hands it out in the background.
                e.fresh = e.link.pending_setpoint().is_some();
                Ok(false)
            }
        }
    }

    fn transact(
        &mut self,
        i: usize,
        packet: Packet,
        clock: &dyn Clock,
        events: &mut Vec<RadioEvent>,
    ) -> Result<(), SchedulerError> {
        let (buf, len) = packet.to_bytes();
        let target = self.links[i].target;
        if packet.is_null() {
            self.counters.polls += 1;
        }
        self.counters.unicast += 1;
        if let Some(c) = self.capture.as_mut() {
            c.record(
                clock.now(),
                Direction::Uplink,
                target.channel,
                target.address,
                &buf[..len],
            );
        }
        let result = self.radio.send_to(&target, &buf[..len]);
        let now = clock.now();
        let e = &mut self.links[i];
        match result {
            Ok(ack) if ack.received => {
                self.counters.acked += 1;
                if let (Some(c), false) = (self.capture.as_mut(), ack.payload().is_empty()) {
                    c.record(
                        now,
                        Direction::Downlink,
                        target.channel,
                        target.address,
                        ack.payload(),
                    );
                }
                let info = AckInfo {
                    retries: ack.retries,
                    power_detector: ack.power_detector,
                    rssi_dbm: ack.rssi_dbm,
                    payload: ack.payload(),
                };
                if let Some(packet) = e.link.on_ack(now, &info) {
                    events.push(RadioEvent::Downlink {
                        id: e.id,
                        at: now,
                        packet,
                    });
                }
                Ok(())
            }
            Ok(_) => {
                e.link.on_no_ack(now);
                Ok(())
            }
            Err(err) => {
                e.link.on_no_ack(now);
                let id = e.id;
                self.transfer_error(Some(id), now, err, events)
            }
        }
    }

    fn send_broadcasts(
        &mut self,
        clock: &dyn Clock,
        events: &mut Vec<RadioEvent>,
    ) -> Result<(), SchedulerError> {
        while let Some(b) = self.broadcasts.pop_front() {
            let asked = b.packets.len() as u64 * u64::from(b.repeats);
            let before = self.counters.broadcast;
            let result = self.send_one_broadcast(&b, clock);
            if let Err(err) = result {
                let sent = self.counters.broadcast - before;
                self.counters.broadcast_failed += asked.saturating_sub(sent);
                if let Err(e) = self.transfer_error(None, clock.now(), err, events) {
                    // The dongle is gone: what was still queued will never go out either.
                    self.counters.broadcast_failed += self.pending_broadcasts();
                    self.broadcasts.clear();
                    return Err(e);
                }
            }
        }
        Ok(())
    }

    /// Record the packets of one broadcast transfer, just before it goes out: the capture
    /// holds what was put on the air, a repeat that failed to go out is the last one there.
    fn capture_broadcast(&mut self, at: Timestamp, channel: u8, packets: &[&Packet]) {
        if let Some(c) = self.capture.as_mut() {
            for p in packets {
                let (buf, len) = p.to_bytes();
                c.record(
                    at,
                    Direction::Uplink,
                    channel,
                    Address::BROADCAST,
                    &buf[..len],
                );
            }
        }
    }

    fn send_one_broadcast(&mut self, b: &Broadcast, clock: &dyn Clock) -> Result<(), RadioError> {
        self.radio.set_data_rate(b.rate)?;
        self.radio.set_channel(b.channel)?;
        self.radio.set_address(Address::BROADCAST)?;
        // Inline mode sends each packet in its own transfer but with no setup cost.
        let pair = self.radio.features().no_ack_double_packet
            && self.radio.inline_mode() == InlineMode::Off;
        for _ in 0..b.repeats {
            let mut rest = &b.packets[..];
            while let Some((first, tail)) = rest.split_first() {
                let (fa, fl) = first.to_bytes();
                // Two equal-length packets share one USB transfer where the firmware splits it.
                if let Some(second) = tail
                    .first()
                    .filter(|s| pair && s.data_len() == first.data_len())
                {
                    let (sa, sl) = second.to_bytes();
                    self.capture_broadcast(clock.now(), b.channel, &[first, second]);
                    self.radio.send_two_no_ack(&fa[..fl], &sa[..sl])?;
                    self.counters.broadcast += 2;
                    // Short pairs cannot be split by the firmware and go as two transfers.
                    if 2 * fl <= crate::crazyradio::MAX_PAYLOAD {
                        self.counters.broadcast_transfers += 1;
                    }
                    rest = &tail[1..];
                } else {
                    self.capture_broadcast(clock.now(), b.channel, &[first]);
                    self.radio.send_packet_no_ack(&fa[..fl])?;
                    self.counters.broadcast += 1;
                    rest = tail;
                }
                self.counters.broadcast_transfers += 1;
            }
        }
        Ok(())
    }

    /// Broadcast radio packets queued and not sent yet (each repeat counts).
    pub fn pending_broadcasts(&self) -> u64 {
        self.broadcasts
            .iter()
            .map(|b| b.packets.len() as u64 * u64::from(b.repeats))
            .sum()
    }

    /// Reliable packets not yet acked, per link that has any, in the order links were added.
    pub fn pending_reliable(&self) -> Vec<(LinkId, usize)> {
        self.links
            .iter()
            .filter(|e| e.link.reliable_len() > 0)
            .map(|e| (e.id, e.link.reliable_len()))
            .collect()
    }

    /// Put every queued broadcast on the air now, every repeat, without waiting for the next
    /// tick (before the dongle is let go: an emergency stop queued last must not be lost).
    pub fn flush_broadcasts(
        &mut self,
        clock: &dyn Clock,
        events: &mut Vec<RadioEvent>,
    ) -> Result<(), SchedulerError> {
        self.send_broadcasts(clock, events)
    }

    /// Send the reliable packets queued for every link (resending until acked, as in the
    /// background phase) until every queue is empty or `deadline` passes; nothing else is
    /// sent, no setpoint and no poll. What is left is in [`RadioScheduler::pending_reliable`].
    pub fn flush_reliable(
        &mut self,
        clock: &dyn Clock,
        deadline: Timestamp,
        events: &mut Vec<RadioEvent>,
    ) -> Result<(), SchedulerError> {
        loop {
            let now = clock.now();
            if now >= deadline || self.links.iter().all(|e| e.link.reliable_len() == 0) {
                return Ok(());
            }
            let mut sent_any = false;
            for i in 0..self.links.len() {
                if self.links[i].link.reliable_len() == 0 {
                    continue;
                }
                if let Some(p) = self.links[i].link.poll_background(clock.now()) {
                    self.transact(i, p, clock, events)?;
                    sent_any = true;
                }
            }
            let now = clock.now();
            for e in &mut self.links {
                e.link.tick(now);
                while let Some(event) = e.link.poll_event() {
                    events.push(RadioEvent::Link { id: e.id, event });
                }
            }
            if !sent_any {
                // Resends of a failing link are paced: wait for the first one due.
                let wake = self
                    .links
                    .iter()
                    .filter(|e| e.link.reliable_len() > 0)
                    .filter_map(|e| e.link.next_deadline())
                    .min()
                    .unwrap_or(deadline)
                    .max(now + Duration::from_micros(100))
                    .min(deadline);
                clock.sleep_until(wake);
            }
        }
    }

    fn transfer_error(
        &mut self,
        id: Option<LinkId>,
        at: Timestamp,
        err: RadioError,
        events: &mut Vec<RadioEvent>,
    ) -> Result<(), SchedulerError> {
        self.counters.usb_errors += 1;
        if matches!(err, RadioError::Usb(UsbError::NoDevice)) {
            return Err(SchedulerError::Dongle(err.to_string()));
        }
        events.push(RadioEvent::TransferError {
            id,
            at,
            error: err.to_string(),
        });
        Ok(())
    }
}
