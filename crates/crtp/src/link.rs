//! The radio link to one Crazyflie as a state machine: safelink, uplink classes, downlink
//! polling, link-lost detection and statistics. No IO, no clock: every call takes `now`.
//!
//! # How it is driven
//!
//! A radio thread owns one [`Link`] per Crazyflie. Every 10 ms tick it asks each link for at most
//! one setpoint packet ([`Link::poll_setpoint`]), then, in the time left, for background traffic
//! ([`Link::poll_background`]). For every packet it gets it performs one USB transaction (bulk
//! OUT, bulk IN) and reports the outcome with exactly one of [`Link::on_ack`] or
//! [`Link::on_no_ack`] before asking that link again; while an answer is outstanding both polls
//! return `None`. [`Link::next_deadline`] says when background traffic becomes due, and
//! [`Link::poll_event`] hands out state changes (connected, safelink fallback, lost, recovered).
//!
//! ```
//! use std::time::Duration;
//! use streamline_core::Timestamp;
//! use streamline_crtp::link::{AckInfo, Link, LinkConfig, LinkEvent};
//! use streamline_crtp::Packet;
//!
//! let mut now = Timestamp::ZERO;
//! let mut link = Link::new(LinkConfig::default(), now);
//! // Safelink handshake: the Crazyflie echoes FF 05 01.
//! let hs = link.poll_background(now).unwrap();
//! assert_eq!(hs.to_vec(), [0xFF, 0x05, 0x01]);
//! link.on_ack(now, &AckInfo::new(&[0xFF, 0x05, 0x01]));
//! assert_eq!(link.poll_event(), Some(LinkEvent::SafelinkEnabled));
//!
//! // A setpoint goes out with the safelink bits up = 0, down = 0.
//! now += Duration::from_millis(10);
//! link.set_setpoint(Packet::new(7, 0, &[0]).unwrap());
//! let sp = link.poll_setpoint(now).unwrap();
//! assert_eq!(sp.header().byte(), 0x70);
//! // The Crazyflie answers with a console packet carrying its down bit 0.
//! let got = link.on_ack(now, &AckInfo::new(&[0x00, b'h', b'i']));
//! assert_eq!(got.unwrap().data(), b"hi");
//! ```
//!
//! # Safelink
//!
//! Safelink gives both directions a one-bit sequence number in header bits 3 (`up`) and 2
//! (`down`) (nrf-firmware: src/esb.c; cflib: crtp/radiodriver.py; protocol reference §2.3):
//!
//! * Enable: the three bytes `FF 05 01` are sent up to [`LinkConfig::handshake_attempts`] times
//!   until an ack payload is exactly `FF 05 01`. The nRF then sets its counters to 1/1, the host
//!   to `up = down = 0`. If no attempt succeeds the link falls back to plain mode, as cflib does,
//!   and reports [`LinkEvent::SafelinkFallback`] with the reason.
//! * Every uplink packet, null packets included, carries `(h & 0xF3) | up << 3 | down << 2`.
//!   Every ack flips `up`. A non-empty ack payload whose bit 2 equals `down` is new: `down` flips
//!   and the payload is delivered with its link bits cleared; otherwise it is a repeat and is
//!   dropped. Without an ack the same packet goes out again with the same bits (bits only change
//!   on acks, so this holds by construction).
//! * The nRF accepts an uplink packet only if its up bit differs from the last one it accepted,
//!   and advances its downlink queue only if the received down bit differs from its own.
//!
//! ## Replacing a packet whose ack was lost
//!
//! When an ack is lost the host cannot know whether the Crazyflie received the packet. If it
//! did, it now holds the current up bit, and *any* other packet sent with that bit is taken for
//! a duplicate and silently dropped, although it is acked. The link therefore tracks who may
//! hold the bit:
//!
//! * A reliable packet (queued with [`Link::queue`]) whose ack was lost is resent identically
//!   before anything else goes out; the next ack proves it was delivered exactly once.
//! * A setpoint whose ack was lost is not resent if a newer setpoint is waiting: the newer one
//!   goes out with the same bits, knowing it may be dropped as a duplicate of the stale one.
//!   When it is acked, it is sent once more with fresh bits (a "confirm copy"), which the
//!   Crazyflie cannot drop. Setpoints are idempotent, so receiving the newest one twice is
//!   harmless, while missing it would leave the stale one in force.
//! * A reliable packet is never sent while the bit might be held by another packet: first the
//!   lost packet is resent identically (or, if several packets may hold it, a null packet is
//!   sent until acked).
//!
//! Without safelink the Crazyflie accepts every packet it receives and advances its downlink
//! queue on every packet: a resent reliable packet whose first ack was lost arrives twice, and a
//! downlink packet whose ack is lost is gone. Link bits are then sent as cflib sends them (both
//! set).
//!
//! ## Firmware behaviour worth knowing (nrf-firmware: src/esb.c, `setupTx`)
//!
//! * With nothing queued the nRF acks with the one-byte payload `F3 | down << 2`; with safelink
//!   it takes part in the bit sequence, so it flips `down` but is never delivered. Every payload
//!   whose header is the null header (`h & 0xF3 == 0xF3`) is link-internal (empty acks, service
//!   replies, RSSI-ack builds) and is never delivered.
//! * After the nRF has answered with a service packet (the safelink reply), the next packet that
//!   advances its queue also drops the head of its downlink queue, which was never sent. So one
//!   queued downlink packet can be lost right after a (re)handshake.
//! * A safelink handshake retried after a reply that was lost is answered with the downlink
//!   queue (or an empty ack) instead of `FF 05 01`; the reply returns on the attempt after.
//!
//! # Link lost
//!
//! The link is declared [`LinkState::Lost`] when no ack has been received for
//! [`LinkConfig::link_lost_after`] (1 s by default, as crazyflie-link-rs does). cflib's rule of
//! 100 consecutive failed packets is available as [`LinkConfig::lost_after_failures`] but off by
//! default: the failure count is rate dependent (100 packets are 100 ms when polling flat out and
//! 1 s when idle), while a silence measured in time means the same at any rate and for any
//! number of Crazyflies sharing a dongle. Loss is reported once ([`LinkEvent::Lost`]); the next
//! ack reports [`LinkEvent::Recovered`]. A Crazyflie that rebooted meanwhile has safelink off, so
//! after a recovery the handshake is run again (if [`LinkConfig::rehandshake_on_recovery`]).
//!
//! # Pacing
//!
//! Null packets poll flat out while downlink data flows; after
//! [`LinkConfig::idle_poll_after_empty`] consecutive answers that brought nothing new they are
//! sent every [`LinkConfig::idle_poll_interval`] (cflib's relaxation). After as many consecutive
//! failures, background resends and reliable packets are paced the same way, so an absent
//! Crazyflie does not eat the air time of the others on the same dongle. Setpoints are never
//! paced.

use std::collections::VecDeque;
use std::time::Duration;

use streamline_core::Timestamp;
use thiserror::Error;

use crate::packet::{Header, Packet};

/// The safelink enable packet: null header, `05` (safelink), `01` (on). The reply echoes it.
pub const SAFELINK_ENABLE: [u8; 3] = [0xFF, 0x05, 0x01];

/// Link bits sent when safelink is off (both set, as cflib and crazyflie_cpp do).
const PLAIN_LINK_BITS: u8 = 0b11;

/// Most retry counts the dongle reports (ARC is at most 15).
pub const RETRY_BUCKETS: usize = 16;

/// Bound on the statistics records kept, whatever the window (a link polled flat out makes
/// about 1000 transactions per second).
const MAX_STATS_RECORDS: usize = 4096;

/// Link parameters. `Default` gives the values below.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkConfig {
    /// Try to enable safelink at start. Default `true` (cflib always tries).
    pub safelink: bool,
    /// Silence after which the link is lost: no ack for this long. Default 1 s.
    pub link_lost_after: Duration,
    /// Also lost after this many consecutive failed transactions (cflib uses 100). Default `None`:
    /// the time rule alone, see the module docs.
    pub lost_after_failures: Option<u32>,
    /// Safelink enable packets sent before falling back to plain mode. Default 10 (cflib).
    pub handshake_attempts: u32,
    /// Consecutive answers without new downlink data (or consecutive failures) after which
    /// polling backs off to `idle_poll_interval`. Default 10 (cflib).
    pub idle_poll_after_empty: u32,
    /// Interval between null packets when idle, and between background packets while failing.
    /// Default 10 ms (cflib).
    pub idle_poll_interval: Duration,
    /// Capacity of the reliable uplink FIFO, packets. Default 32.
    pub reliable_queue_len: usize,
    /// Length of the statistics window. Default 1 s.
    pub stats_window: Duration,
    /// Run the safelink handshake again when the link recovers after being lost. Default `true`.
    pub rehandshake_on_recovery: bool,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            safelink: true,
            link_lost_after: Duration::from_secs(1),
            lost_after_failures: None,
            handshake_attempts: 10,
            idle_poll_after_empty: 10,
            idle_poll_interval: Duration::from_millis(10),
            reliable_queue_len: 32,
            stats_window: Duration::from_secs(1),
            rehandshake_on_recovery: true,
        }
    }
}

/// What the dongle reported for an acked packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AckInfo<'a> {
    /// Retransmissions the dongle needed (ARC_CNT, 0..=15).
    pub retries: u8,
    /// Power detector: ack received above about −64 dBm.
    pub power_detector: bool,
    /// Received signal strength of the ack, dBm, when the dongle reports it (Crazyradio 2.0
    /// inline mode with RSSI).
    pub rssi_dbm: Option<i16>,
    /// Ack payload, 0..=32 bytes.
    pub payload: &'a [u8],
}

impl<'a> AckInfo<'a> {
    /// An ack with `payload`, no retries, no power detector, no RSSI.
    pub fn new(payload: &'a [u8]) -> Self {
        AckInfo {
            retries: 0,
            power_detector: false,
            rssi_dbm: None,
            payload,
        }
    }
}

/// Where the link stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkState {
    /// Not yet heard from, or the safelink handshake is still running.
    Connecting,
    /// Acks are arriving.
    Connected,
    /// No ack for [`LinkConfig::link_lost_after`] (or too many failures).
    Lost {
        /// When the Crazyflie was last heard (start of the silence; the link's creation time if
        /// it never was).
        since: Timestamp,
    },
}

/// Why the safelink handshake gave up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SafelinkFailure {
    /// No attempt was acked.
    NoAck {
        /// attempts sent
        attempts: u32,
    },
    /// Acks came back, but none with the payload `FF 05 01` (firmware without safelink, or
    /// replies lost).
    UnexpectedReply {
        /// attempts sent
        attempts: u32,
        /// payload of the last ack received during the handshake
        last_reply: Vec<u8>,
    },
}

/// Why a link was declared lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LostReason {
    /// No ack for this long.
    Silence(Duration),
    /// This many consecutive failed transactions.
    Failures(u32),
}

/// A change of state, reported once through [`Link::poll_event`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkEvent {
    /// The safelink handshake succeeded.
    SafelinkEnabled,
    /// The handshake failed; the link carries on without safelink.
    SafelinkFallback {
        /// why
        reason: SafelinkFailure,
    },
    /// The link left [`LinkState::Connecting`].
    Connected {
        /// whether safelink is on
        safelink: bool,
    },
    /// The link went silent.
    Lost {
        /// when the Crazyflie was last heard
        since: Timestamp,
        /// when the loss was detected
        detected_at: Timestamp,
        /// which rule fired
        reason: LostReason,
    },
    /// An ack arrived on a lost link.
    Recovered {
        /// time of the ack
        at: Timestamp,
        /// silence that ended, from the last ack before the loss
        silent_for: Duration,
    },
}

/// The reliable queue is full; the packet is handed back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("reliable uplink queue is full")]
pub struct QueueFull(pub Packet);

/// Round-trip latency from `poll_*` to `on_ack` over the statistics window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Latency {
    /// shortest
    pub min: Duration,
    /// mean
    pub mean: Duration,
    /// longest
    pub max: Duration,
    /// 99th percentile (nearest rank)
    pub p99: Duration,
}

/// Counters since the link was created.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkTotals {
    /// transactions (packets handed out and answered)
    pub sent: u64,
    /// transactions acked
    pub acked: u64,
    /// downlink packets delivered
    pub downlink_packets: u64,
    /// downlink payload bytes delivered, header included
    pub downlink_bytes: u64,
    /// safelink repeats dropped
    pub duplicates_dropped: u64,
    /// ack payloads that were not a valid CRTP packet
    pub decode_errors: u64,
    /// setpoints replaced by a newer one before being sent
    pub setpoints_superseded: u64,
    /// confirm copies of setpoints sent after a lost ack (see the module docs)
    pub setpoint_confirm_copies: u64,
    /// reliable packets acked
    pub reliable_delivered: u64,
}

/// Link statistics over the sliding window ending at the `now` passed to [`Link::stats`].
#[derive(Debug, Clone, PartialEq)]
pub struct LinkStats {
    /// window length
    pub window: Duration,
    /// transactions answered in the window
    pub sent: u32,
    /// of which acked
    pub acked: u32,
    /// acked / sent, 0..=1; `None` without transactions
    pub ack_rate: Option<f64>,
    /// mean dongle retries per acked packet
    pub retries_mean: Option<f64>,
    /// most retries of an acked packet
    pub retries_max: u8,
    /// acked packets by retry count (index = retries)
    pub retries_histogram: [u32; RETRY_BUCKETS],
    /// share of acked packets with the power detector set, 0..=1
    pub power_detector_ratio: Option<f64>,
    /// RSSI of the last ack that carried one, dBm (not limited to the window)
    pub rssi_last_dbm: Option<i16>,
    /// mean RSSI over acks in the window that carried one, dBm
    pub rssi_mean_dbm: Option<f64>,
    /// round-trip latency of acked packets
    pub latency: Option<Latency>,
    /// downlink packets delivered in the window
    pub downlink_packets: u32,
    /// downlink bytes delivered in the window, headers included
    pub downlink_bytes: u32,
    /// failed transactions since the last ack
    pub consecutive_failures: u32,
    /// counters since creation
    pub totals: LinkTotals,
}

#[derive(Debug, Clone, Copy)]
struct Record {
    at: Timestamp,
    acked: bool,
    retries: u8,
    power_detector: bool,
    rssi_dbm: Option<i16>,
    rtt: Duration,
    downlink_bytes: u8,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Handshake,
    Setpoint,
    Reliable,
    Null,
}

#[derive(Debug, Clone, Copy)]
struct InFlight {
    /// the packet as handed in by the caller, before link bits
    original: Packet,
    kind: Kind,
    sent_at: Timestamp,
    /// false if the Crazyflie may drop it as a duplicate of another packet
    certain: bool,
}

/// Who may hold the current up bit on the Crazyflie side (safelink only).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Holder {
    /// The last transaction was acked: the next packet is accepted if received.
    Free,
    /// The ack of exactly this packet was lost: resending it identically is safe.
    Maybe { original: Packet, kind: Kind },
    /// Several packets may hold the bit.
    Unknown,
}

#[derive(Debug, Clone)]
struct Handshake {
    attempts: u32,
    last_reply: Option<Vec<u8>>,
}

/// The link state machine for one Crazyflie. See the module docs.
#[derive(Debug, Clone)]
pub struct Link {
    config: LinkConfig,
    state: LinkState,
    handshake: Option<Handshake>,
    safelink_active: bool,
    ever_acked: bool,
    up: u8,
    down: u8,
    holder: Holder,
    setpoint: Option<Packet>,
    /// the pending setpoint may also go out in the background phase
    setpoint_owed: bool,
    reliable: VecDeque<Packet>,
    in_flight: Option<InFlight>,
    last_heard: Timestamp,
    last_resolved: Timestamp,
    next_poll_due: Timestamp,
    consecutive_quiet: u32,
    consecutive_failures: u32,
    events: VecDeque<LinkEvent>,
    records: VecDeque<Record>,
    rssi_last_dbm: Option<i16>,
    totals: LinkTotals,
}

impl Link {
    /// A link created at `now`; with safelink configured it starts with the handshake.
    pub fn new(config: LinkConfig, now: Timestamp) -> Self {
        let handshake = config.safelink.then_some(Handshake {
            attempts: 0,
            last_reply: None,
        });
        Link {
            config,
            state: LinkState::Connecting,
            handshake,
            safelink_active: false,
            ever_acked: false,
            up: 0,
            down: 0,
            holder: Holder::Free,
            setpoint: None,
            setpoint_owed: false,
            reliable: VecDeque::new(),
            in_flight: None,
            last_heard: now,
            last_resolved: now,
            next_poll_due: now,
            consecutive_quiet: 0,
            consecutive_failures: 0,
            events: VecDeque::new(),
            records: VecDeque::new(),
            rssi_last_dbm: None,
            totals: LinkTotals::default(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &LinkConfig {
        &self.config
    }

    /// Current state.
    pub fn state(&self) -> LinkState {
        self.state
    }

    /// True while safelink is on.
    pub fn safelink_active(&self) -> bool {
        self.safelink_active
    }

    /// Current safelink counters `(up, down)`, each 0 or 1.
    pub fn sequence_bits(&self) -> (u8, u8) {
        (self.up, self.down)
    }

    /// Next state change, oldest first.
    pub fn poll_event(&mut self) -> Option<LinkEvent> {
        self.events.pop_front()
    }

    /// Make `packet` the setpoint to send, replacing any setpoint not yet sent.
    pub fn set_setpoint(&mut self, packet: Packet) {
        if self.setpoint.replace(packet).is_some() {
            self.totals.setpoints_superseded += 1;
        }
    }

    /// The setpoint waiting to be sent, if any.
    pub fn pending_setpoint(&self) -> Option<&Packet> {
        self.setpoint.as_ref()
    }

    /// Append `packet` to the reliable FIFO: it is resent until acked and never overtaken by
    /// later reliable packets.
    pub fn queue(&mut self, packet: Packet) -> Result<(), QueueFull> {
        if self.reliable.len() >= self.config.reliable_queue_len {
            return Err(QueueFull(packet));
        }
        self.reliable.push_back(packet);
        Ok(())
    }

    /// Reliable packets not yet acked (the one in flight included).
    pub fn reliable_len(&self) -> usize {
        self.reliable.len()
    }

    /// True while a packet handed out awaits its `on_ack`/`on_no_ack`.
    pub fn awaiting_answer(&self) -> bool {
        self.in_flight.is_some()
    }

    /// The packet for this tick's setpoint slot, with link bits applied.
    ///
    /// Returns the pending setpoint; `None` without one, during the handshake, or while an
    /// answer is outstanding. If a reliable packet's ack was lost it must be resent before
    /// anything else, so then that resend is returned and the setpoint follows in the
    /// background phase of the same tick.
    pub fn poll_setpoint(&mut self, now: Timestamp) -> Option<Packet> {
        self.check_lost(now);
        if self.in_flight.is_some() || self.setpoint.is_none() {
            return None;
        }
        if self.handshake.is_some() {
            self.setpoint_owed = true;
            return None;
        }
        if let Holder::Maybe {
            original,
            kind: Kind::Reliable,
        } = self.holder
        {
            self.setpoint_owed = true;
            return Some(self.transmit(now, original, Kind::Reliable));
        }
        let sp = self.setpoint.take()?;
        self.setpoint_owed = false;
        Some(self.transmit(now, sp, Kind::Setpoint))
    }

    /// Background traffic, with link bits applied: the handshake, obligatory resends, a
    /// deferred setpoint, the next reliable packet, or a null packet if polling is due.
    /// `None` when nothing is due (see [`Link::next_deadline`]) or an answer is outstanding.
    pub fn poll_background(&mut self, now: Timestamp) -> Option<Packet> {
        self.check_lost(now);
        if self.in_flight.is_some() {
            return None;
        }
        if self.handshake.is_some() {
            return Some(self.transmit(now, safelink_enable_packet(), Kind::Handshake));
        }
        let work_allowed = !self.failing() || now >= self.paced_until();
        if let Holder::Maybe {
            original,
            kind: Kind::Reliable,
        } = self.holder
        {
            return work_allowed.then(|| self.transmit(now, original, Kind::Reliable));
        }
        if self.setpoint_owed && work_allowed {
            if let Some(sp) = self.setpoint.take() {
                self.setpoint_owed = false;
                return Some(self.transmit(now, sp, Kind::Setpoint));
            }
        }
        if let Some(&front) = self.reliable.front() {
            if !work_allowed {
                return None;
            }
            if self.safelink_active {
                match self.holder {
                    Holder::Free => {}
                    // Resolve who holds the bit before a packet that must not be dropped.
                    Holder::Maybe { original, kind } => {
                        return Some(self.transmit(now, original, kind));
                    }
                    Holder::Unknown => return Some(self.transmit(now, Packet::NULL, Kind::Null)),
                }
            }
            return Some(self.transmit(now, front, Kind::Reliable));
        }
        (now >= self.next_poll_due).then(|| self.transmit(now, Packet::NULL, Kind::Null))
    }

    /// When [`Link::poll_background`] next has something to send: a time not later than now
    /// means at once. `None` while an answer is outstanding.
    pub fn next_deadline(&self) -> Option<Timestamp> {
        if self.in_flight.is_some() {
            return None;
        }
        if self.handshake.is_some() {
            return Some(self.last_resolved);
        }
        let work = matches!(
            self.holder,
            Holder::Maybe {
                kind: Kind::Reliable,
                ..
            }
        ) || (self.setpoint_owed && self.setpoint.is_some())
            || !self.reliable.is_empty();
        if work {
            let due = if self.failing() {
                self.paced_until()
            } else {
                self.last_resolved
            };
            return Some(due);
        }
        Some(self.next_poll_due)
    }

    /// Report that the packet last handed out was acked. Returns the downlink packet it
    /// delivered, if any (link bits cleared).
    pub fn on_ack(&mut self, now: Timestamp, ack: &AckInfo<'_>) -> Option<Packet> {
        let sent = self.in_flight.take()?;
        self.last_resolved = now;
        self.consecutive_failures = 0;
        self.totals.sent += 1;
        self.totals.acked += 1;
        if ack.rssi_dbm.is_some() {
            self.rssi_last_dbm = ack.rssi_dbm;
        }
        self.ever_acked = true;
        if let LinkState::Lost { since } = self.state {
            self.events.push_back(LinkEvent::Recovered {
                at: now,
                silent_for: now - since,
            });
            self.state = LinkState::Connected;
            if self.config.safelink && self.config.rehandshake_on_recovery {
                self.safelink_active = false;
                self.handshake = Some(Handshake {
                    attempts: 0,
                    last_reply: None,
                });
            }
        }
        self.last_heard = now;

        let delivered = if sent.kind == Kind::Handshake {
            self.handshake_answer(Some(ack.payload))
        } else {
            self.sequence_ack(sent, ack.payload)
        };

        if self.state == LinkState::Connecting && self.handshake.is_none() {
            self.state = LinkState::Connected;
            self.events.push_back(LinkEvent::Connected {
                safelink: self.safelink_active,
            });
        }

        let bytes = delivered.map_or(0, |p| 1 + p.data_len() as u8);
        if delivered.is_some() {
            self.totals.downlink_packets += 1;
            self.totals.downlink_bytes += u64::from(bytes);
            self.consecutive_quiet = 0;
        } else {
            self.consecutive_quiet = self.consecutive_quiet.saturating_add(1);
        }
        self.schedule_poll(now);
        self.record(Record {
            at: now,
            acked: true,
            retries: ack.retries,
            power_detector: ack.power_detector,
            rssi_dbm: ack.rssi_dbm,
            rtt: now - sent.sent_at,
            downlink_bytes: bytes,
        });
        delivered
    }

    /// Report that the packet last handed out was not acked (all dongle retries failed).
    pub fn on_no_ack(&mut self, now: Timestamp) {
        let Some(sent) = self.in_flight.take() else {
            return;
        };
        self.last_resolved = now;
        self.totals.sent += 1;
        self.consecutive_failures = self.consecutive_failures.saturating_add(1);
        self.consecutive_quiet = self.consecutive_quiet.saturating_add(1);
        if sent.kind == Kind::Handshake {
            self.handshake_answer(None);
        } else {
            if self.safelink_active {
                self.holder = if sent.certain {
                    Holder::Maybe {
                        original: sent.original,
                        kind: sent.kind,
                    }
                } else {
                    Holder::Unknown
                };
            }
            if sent.kind == Kind::Setpoint {
                // Resend it unless a newer one is waiting; either way get it out this tick.
                if self.setpoint.is_none() {
                    self.setpoint = Some(sent.original);
                }
                self.setpoint_owed = true;
            }
        }
        if self.state == LinkState::Connecting && self.handshake.is_none() && self.ever_acked {
            self.state = LinkState::Connected;
            self.events.push_back(LinkEvent::Connected {
                safelink: self.safelink_active,
            });
        }
        self.schedule_poll(now);
        self.record(Record {
            at: now,
            acked: false,
            retries: 0,
            power_detector: false,
            rssi_dbm: None,
            rtt: now - sent.sent_at,
            downlink_bytes: 0,
        });
        self.check_lost(now);
    }

    /// Check the link-lost rules at `now` (the polls and `on_no_ack` do this too).
    pub fn tick(&mut self, now: Timestamp) {
        self.check_lost(now);
    }

    /// Statistics over the window ending at `now`.
    pub fn stats(&self, now: Timestamp) -> LinkStats {
        let start = Timestamp::from_nanos(
            now.as_nanos()
                .saturating_sub(u64::try_from(self.config.stats_window.as_nanos()).unwrap_or(u64::MAX)),
        );
        let window: Vec<&Record> = self
            .records
            .iter()
            .filter(|r| r.at > start && r.at <= now)
            .collect();
        let sent = window.len() as u32;
        let acked: Vec<&&Record> = window.iter().filter(|r| r.acked).collect();
        let n_acked = acked.len() as u32;
        let mut hist = [0u32; RETRY_BUCKETS];
        let mut retries_max = 0u8;
        let mut retries_sum = 0u64;
        let mut power = 0u32;
        let mut rssi_sum = 0i64;
        let mut rssi_n = 0u32;
        let mut rtts: Vec<Duration> = Vec::with_capacity(acked.len());
        let mut downlink_packets = 0u32;
        let mut downlink_bytes = 0u32;
        for r in &acked {
            let bucket = usize::from(r.retries).min(RETRY_BUCKETS - 1);
            hist[bucket] += 1;
            retries_max = retries_max.max(r.retries);
            retries_sum += u64::from(r.retries);
            power += u32::from(r.power_detector);
            if let Some(rssi) = r.rssi_dbm {
                rssi_sum += i64::from(rssi);
                rssi_n += 1;
            }
            rtts.push(r.rtt);
            if r.downlink_bytes > 0 {
                downlink_packets += 1;
                downlink_bytes += u32::from(r.downlink_bytes);
            }
        }
        let ratio = |num: u64, den: u32| (den > 0).then(|| num as f64 / f64::from(den));
        rtts.sort_unstable();
        let latency = (!rtts.is_empty()).then(|| {
            let total: Duration = rtts.iter().sum();
            // Nearest rank: the smallest value with at least 99 % of samples at or below it.
            let rank = (rtts.len() * 99).div_ceil(100).max(1);
            Latency {
                min: rtts[0],
                mean: total / rtts.len() as u32,
                max: rtts[rtts.len() - 1],
                p99: rtts[rank - 1],
            }
        });
        LinkStats {
            window: self.config.stats_window,
            sent,
            acked: n_acked,
            ack_rate: ratio(u64::from(n_acked), sent),
            retries_mean: ratio(retries_sum, n_acked),
            retries_max,
            retries_histogram: hist,
            power_detector_ratio: ratio(u64::from(power), n_acked),
            rssi_last_dbm: self.rssi_last_dbm,
            rssi_mean_dbm: (rssi_n > 0).then(|| rssi_sum as f64 / f64::from(rssi_n)),
            latency,
            downlink_packets,
            downlink_bytes,
            consecutive_failures: self.consecutive_failures,
            totals: self.totals,
        }
    }

    // ---- internals ----

    fn failing(&self) -> bool {
        self.consecutive_failures >= self.config.idle_poll_after_empty
    }

    fn paced_until(&self) -> Timestamp {
        self.last_resolved + self.config.idle_poll_interval
    }

    fn schedule_poll(&mut self, now: Timestamp) {
        self.next_poll_due = if self.consecutive_quiet >= self.config.idle_poll_after_empty {
            now + self.config.idle_poll_interval
        } else {
            now
        };
    }

    /// Apply link bits, remember what is in flight and hand out the on-air packet.
    fn transmit(&mut self, now: Timestamp, original: Packet, kind: Kind) -> Packet {
        let (on_air, certain) = if kind == Kind::Handshake {
            (original, true)
        } else if self.safelink_active {
            let certain = match self.holder {
                Holder::Free => true,
                Holder::Maybe {
                    original: held,
                    kind: held_kind,
                } => held == original && held_kind == kind,
                Holder::Unknown => false,
            };
            (original.with_link_bits(self.up << 1 | self.down), certain)
        } else {
            (original.with_link_bits(PLAIN_LINK_BITS), true)
        };
        self.in_flight = Some(InFlight {
            original,
            kind,
            sent_at: now,
            certain,
        });
        on_air
    }

    /// Ack of a non-handshake packet: sequence bits, uplink bookkeeping, downlink filter.
    fn sequence_ack(&mut self, sent: InFlight, payload: &[u8]) -> Option<Packet> {
        match sent.kind {
            Kind::Reliable => {
                if self.reliable.front() == Some(&sent.original) {
                    self.reliable.pop_front();
                    self.totals.reliable_delivered += 1;
                }
            }
            Kind::Setpoint if !sent.certain => {
                // It may have been dropped as a duplicate: send it again with fresh bits unless
                // a newer one already waits.
                if self.setpoint.is_none() {
                    self.setpoint = Some(sent.original);
                    self.totals.setpoint_confirm_copies += 1;
                }
                self.setpoint_owed = true;
            }
            _ => {}
        }
        if !self.safelink_active {
            return self.decode_downlink(payload);
        }
        self.up ^= 1;
        self.holder = Holder::Free;
        let &first = payload.first()?;
        if first & 0x04 == self.down << 2 {
            self.down ^= 1;
            self.decode_downlink(payload)
        } else {
            self.totals.duplicates_dropped += 1;
            None
        }
    }

    /// A new ack payload to CRTP: link-internal (null-header) payloads and empty ones are not
    /// delivered; invalid ones are counted.
    fn decode_downlink(&mut self, payload: &[u8]) -> Option<Packet> {
        let &first = payload.first()?;
        if Header::from_byte(first).is_null() {
            return None;
        }
        match Packet::try_from(payload) {
            Ok(p) => Some(p.with_link_bits(0)),
            Err(_) => {
                self.totals.decode_errors += 1;
                None
            }
        }
    }

    /// Outcome of a handshake attempt; `None` for no ack.
    fn handshake_answer(&mut self, payload: Option<&[u8]>) -> Option<Packet> {
        let hs = self.handshake.as_mut()?;
        hs.attempts += 1;
        let mut delivered = None;
        if let Some(p) = payload {
            if p == SAFELINK_ENABLE {
                self.handshake = None;
                self.safelink_active = true;
                self.up = 0;
                self.down = 0;
                self.holder = Holder::Free;
                self.events.push_back(LinkEvent::SafelinkEnabled);
                return None;
            }
            hs.last_reply = Some(p.to_vec());
            // Without sequence bits in force a real packet here is new: deliver it as plain
            // mode would (the nRF considers it sent).
            delivered = self.decode_downlink(p);
        }
        let Some(hs) = self.handshake.as_ref() else {
            return delivered;
        };
        if hs.attempts >= self.config.handshake_attempts {
            let reason = match &hs.last_reply {
                None => SafelinkFailure::NoAck {
                    attempts: hs.attempts,
                },
                Some(r) => SafelinkFailure::UnexpectedReply {
                    attempts: hs.attempts,
                    last_reply: r.clone(),
                },
            };
            self.handshake = None;
            self.safelink_active = false;
            self.events.push_back(LinkEvent::SafelinkFallback { reason });
        }
        delivered
    }

    fn check_lost(&mut self, now: Timestamp) {
        if matches!(self.state, LinkState::Lost { .. }) {
            return;
        }
        let silence = now - self.last_heard;
        let reason = if silence >= self.config.link_lost_after {
            Some(LostReason::Silence(silence))
        } else {
            self.config
                .lost_after_failures
                .filter(|&n| self.consecutive_failures >= n)
                .map(LostReason::Failures)
        };
        if let Some(reason) = reason {
            self.state = LinkState::Lost {
                since: self.last_heard,
            };
            self.events.push_back(LinkEvent::Lost {
                since: self.last_heard,
                detected_at: now,
                reason,
            });
        }
    }

    fn record(&mut self, r: Record) {
        let horizon = r.at.as_nanos().saturating_sub(
            u64::try_from(self.config.stats_window.as_nanos()).unwrap_or(u64::MAX),
        );
        while self
            .records
            .front()
            .is_some_and(|f| f.at.as_nanos() <= horizon || self.records.len() >= MAX_STATS_RECORDS)
        {
            self.records.pop_front();
        }
        self.records.push_back(r);
    }
}

fn safelink_enable_packet() -> Packet {
    // Two data bytes after a valid header: construction cannot fail.
    Packet::with_header(Header::from_byte(SAFELINK_ENABLE[0]), &SAFELINK_ENABLE[1..])
        .unwrap_or(Packet::NULL)
}
