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
//! sent every [`LinkConfig::idle_poll_interval`] (cflib's relaxation). An answer counts as
//! empty when it delivers nothing: no payload, a repeat, or a null-header payload such as the
//! nRF's one-byte empty-ack marker. (cflib counts only zero-length payloads, which the nRF
//! firmware never sends, and hands the markers up as packets.) After as many consecutive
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
    connected_once: bool,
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
            connected_once: false,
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
    /// delivered, if any (link bits cleared). Ignored when no packet is outstanding.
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
        let recovered = if let LinkState::Lost { since } = self.state {
            self.events.push_back(LinkEvent::Recovered {
                at: now,
                silent_for: now - since,
            });
            // A link lost before it ever connected still reports `Connected` once.
            self.state = if self.connected_once {
                LinkState::Connected
            } else {
                LinkState::Connecting
            };
            true
        } else {
            false
        };
        self.last_heard = now;

        // The ack is read under the rules it was sent with; a re-handshake starts after it.
        let delivered = if sent.kind == Kind::Handshake {
            self.handshake_answer(Some(ack.payload))
        } else {
            self.sequence_ack(sent, ack.payload)
        };
        if recovered
            && sent.kind != Kind::Handshake
            && self.handshake.is_none()
            && self.config.safelink
            && self.config.rehandshake_on_recovery
        {
            self.safelink_active = false;
            self.holder = Holder::Free;
            self.handshake = Some(Handshake {
                attempts: 0,
                last_reply: None,
            });
        }
        self.enter_connected_if_ready();

        let bytes = delivered.map_or(0, |p| 1 + p.data_len() as u8);
        if delivered.is_some() {
            self.totals.downlink_packets += 1;
            self.totals.downlink_bytes += u64::from(bytes);
            self.consecutive_quiet = 0;
        } else if sent.kind == Kind::Handshake {
            // Handshake replies are not polls: idle counting starts afterwards, as in cflib.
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
    /// Ignored when no packet is outstanding.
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
        self.enter_connected_if_ready();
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
        let start = Timestamp::from_nanos(now.as_nanos().saturating_sub(
            u64::try_from(self.config.stats_window.as_nanos()).unwrap_or(u64::MAX),
        ));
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

    fn enter_connected_if_ready(&mut self) {
        if self.state == LinkState::Connecting && self.handshake.is_none() && self.ever_acked {
            self.state = LinkState::Connected;
            self.connected_once = true;
            self.events.push_back(LinkEvent::Connected {
                safelink: self.safelink_active,
            });
        }
    }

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
            Kind::Reliable if self.reliable.front() == Some(&sent.original) => {
                self.reliable.pop_front();
                self.totals.reliable_delivered += 1;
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
        // Any ack settles who holds the bit (and in plain mode there is nothing to settle).
        self.holder = Holder::Free;
        if !self.safelink_active {
            return self.decode_downlink(payload);
        }
        self.up ^= 1;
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
            self.holder = Holder::Free;
            self.events
                .push_back(LinkEvent::SafelinkFallback { reason });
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
        let horizon = r
            .at
            .as_nanos()
            .saturating_sub(u64::try_from(self.config.stats_window.as_nanos()).unwrap_or(u64::MAX));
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ms(n: u64) -> Timestamp {
        Timestamp::from_millis(n)
    }

    fn reliable(seq: u32) -> Packet {
        Packet::new(2, 2, &seq.to_le_bytes()).unwrap()
    }

    fn setpoint(seq: u32) -> Packet {
        Packet::new(3, 0, &seq.to_le_bytes()).unwrap()
    }

    fn events(link: &mut Link) -> Vec<LinkEvent> {
        std::iter::from_fn(|| link.poll_event()).collect()
    }

    /// A link whose handshake succeeded at `now`: up = down = 0.
    fn handshaken(config: LinkConfig, now: Timestamp) -> Link {
        let mut link = Link::new(config, now);
        let hs = link.poll_background(now).unwrap();
        assert_eq!(hs.to_vec(), SAFELINK_ENABLE);
        assert_eq!(link.on_ack(now, &AckInfo::new(&SAFELINK_ENABLE)), None);
        assert!(link.safelink_active());
        assert_eq!(
            events(&mut link),
            vec![
                LinkEvent::SafelinkEnabled,
                LinkEvent::Connected { safelink: true }
            ]
        );
        link
    }

    /// The empty-ack marker the nRF would send with its current down bit equal to the host's.
    fn empty_ack(link: &Link) -> [u8; 1] {
        [0xF3 | link.sequence_bits().1 << 2]
    }

    #[test]
    fn protocol_reference_9_1_null_packet_headers() {
        // cflib `_send_packet_safe` three times from up = down = 0 with fake acks F7, F3, F7.
        let mut link = handshaken(LinkConfig::default(), ms(0));
        let mut headers = Vec::new();
        for ack in [0xF7u8, 0xF3, 0xF7] {
            let p = link.poll_background(ms(0)).unwrap();
            assert!(p.is_null() && p.data_len() == 0);
            headers.push(p.header().byte());
            assert_eq!(link.on_ack(ms(0), &AckInfo::new(&[ack])), None);
        }
        assert_eq!(headers, [0xF3, 0xFB, 0xF7]);
        assert_eq!(link.sequence_bits(), (1, 0));
    }

    #[test]
    fn handshake_retries_until_echo() {
        let mut link = Link::new(LinkConfig::default(), ms(0));
        assert_eq!(link.state(), LinkState::Connecting);
        // Setpoints wait for the handshake.
        link.set_setpoint(setpoint(1));
        assert_eq!(link.poll_setpoint(ms(0)), None);
        // Attempt 1: no ack; attempt 2: an empty ack (the nRF's answer after a lost reply).
        assert_eq!(
            link.poll_background(ms(0)).unwrap().to_vec(),
            SAFELINK_ENABLE
        );
        link.on_no_ack(ms(1));
        assert_eq!(
            link.poll_background(ms(1)).unwrap().to_vec(),
            SAFELINK_ENABLE
        );
        link.on_ack(ms(2), &AckInfo::new(&[0xF7]));
        assert_eq!(link.state(), LinkState::Connecting);
        assert_eq!(
            link.poll_background(ms(2)).unwrap().to_vec(),
            SAFELINK_ENABLE
        );
        link.on_ack(ms(3), &AckInfo::new(&SAFELINK_ENABLE));
        assert_eq!(link.state(), LinkState::Connected);
        assert_eq!(link.sequence_bits(), (0, 0));
        // The deferred setpoint goes out in the background phase with bits 00.
        let sp = link.poll_background(ms(3)).unwrap();
        assert_eq!(sp.header().byte(), 0x30);
        assert_eq!(sp.data(), setpoint(1).data());
    }

    #[test]
    fn handshake_without_any_ack_falls_back_to_plain_mode() {
        let mut link = Link::new(LinkConfig::default(), ms(0));
        for i in 0..10 {
            let p = link.poll_background(ms(i)).unwrap();
            assert_eq!(p.to_vec(), SAFELINK_ENABLE, "attempt {i}");
            link.on_no_ack(ms(i));
        }
        assert!(!link.safelink_active());
        assert_eq!(
            events(&mut link),
            vec![LinkEvent::SafelinkFallback {
                reason: SafelinkFailure::NoAck { attempts: 10 }
            }]
        );
        assert_eq!(link.state(), LinkState::Connecting);
        // Plain mode: cflib's link bits, null packet FF.
        let p = link.poll_background(ms(20)).unwrap();
        assert_eq!(p.to_vec(), [0xFF]);
        link.on_ack(ms(20), &AckInfo::new(&[0xF3]));
        assert_eq!(
            events(&mut link),
            vec![LinkEvent::Connected { safelink: false }]
        );
        link.set_setpoint(Packet::new(7, 0, &[0]).unwrap());
        assert_eq!(link.poll_setpoint(ms(30)).unwrap().header().byte(), 0x7C);
    }

    #[test]
    fn handshake_with_wrong_replies_records_the_last_one() {
        let config = LinkConfig {
            handshake_attempts: 3,
            ..LinkConfig::default()
        };
        let mut link = Link::new(config, ms(0));
        for reply in [[0xF7u8].as_slice(), &[0x0C, b'x'], &[0xFF, 0x05]] {
            link.poll_background(ms(0)).unwrap();
            let got = link.on_ack(ms(0), &AckInfo::new(reply));
            // A real packet arriving during the handshake is delivered, link bits cleared.
            if reply[0] == 0x0C {
                assert_eq!(got.unwrap().to_vec(), [0x00, b'x']);
            } else {
                assert_eq!(got, None);
            }
        }
        assert_eq!(
            events(&mut link),
            vec![
                LinkEvent::SafelinkFallback {
                    reason: SafelinkFailure::UnexpectedReply {
                        attempts: 3,
                        last_reply: vec![0xFF, 0x05]
                    }
                },
                LinkEvent::Connected { safelink: false }
            ]
        );
    }

    #[test]
    fn safelink_disabled_in_config_skips_the_handshake() {
        let config = LinkConfig {
            safelink: false,
            ..LinkConfig::default()
        };
        let mut link = Link::new(config, ms(0));
        assert_eq!(link.poll_background(ms(0)).unwrap().to_vec(), [0xFF]);
    }

    #[test]
    fn duplicate_downlink_is_dropped_and_link_bits_cleared() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        // Log data on port 5 channel 2, nRF down bit 0 = host down 0: new.
        link.poll_background(ms(0)).unwrap();
        let got = link.on_ack(ms(0), &AckInfo::new(&[0x52, 1, 2, 3])).unwrap();
        assert_eq!(got.to_vec(), [0x52, 1, 2, 3]);
        assert_eq!(link.sequence_bits().1, 1);
        // The same packet again (its ack was taken for lost by the nRF): bit 2 is 0 != 1.
        link.poll_background(ms(0)).unwrap();
        assert_eq!(link.on_ack(ms(0), &AckInfo::new(&[0x52, 1, 2, 3])), None);
        assert_eq!(link.stats(ms(0)).totals.duplicates_dropped, 1);
        // The next one carries bit 2 = 1, delivered with the bits masked off.
        link.poll_background(ms(0)).unwrap();
        let got = link.on_ack(ms(0), &AckInfo::new(&[0x56, 4])).unwrap();
        assert_eq!(got.to_vec(), [0x52, 4]);
        assert_eq!(link.stats(ms(0)).totals.downlink_packets, 2);
    }

    #[test]
    fn invalid_downlink_payload_is_counted_not_delivered() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        link.poll_background(ms(0)).unwrap();
        // A generic setpoint of the wrong length is not a valid packet.
        assert_eq!(link.on_ack(ms(0), &AckInfo::new(&[0x70, 8, 0])), None);
        let s = link.stats(ms(0));
        assert_eq!(s.totals.decode_errors, 1);
        assert_eq!(s.totals.downlink_packets, 0);
        // It still consumed its sequence slot.
        assert_eq!(link.sequence_bits(), (1, 1));
    }

    #[test]
    fn reliable_resend_after_no_ack_has_identical_bits_and_comes_first() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        link.queue(reliable(7)).unwrap();
        let first = link.poll_background(ms(0)).unwrap();
        assert_eq!(first.header().byte(), 0x22);
        assert_eq!(link.poll_background(ms(0)), None, "answer outstanding");
        link.on_no_ack(ms(1));
        // A setpoint is waiting, but the reliable packet goes out first, unchanged.
        link.set_setpoint(setpoint(1));
        let again = link.poll_setpoint(ms(1)).unwrap();
        assert_eq!(again, first);
        link.on_no_ack(ms(2));
        let again = link.poll_background(ms(2)).unwrap();
        assert_eq!(again, first);
        assert_eq!(link.reliable_len(), 1);
        link.on_ack(ms(3), &AckInfo::new(&empty_ack(&link)));
        assert_eq!(link.reliable_len(), 0);
        assert_eq!(link.stats(ms(3)).totals.reliable_delivered, 1);
        // The setpoint deferred from the setpoint slot follows in the same tick, fresh bits.
        let sp = link.poll_background(ms(3)).unwrap();
        assert_eq!(sp.header().byte(), 0x3C);
        assert_eq!(sp.data(), setpoint(1).data());
    }

    #[test]
    fn setpoints_are_latest_wins() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        link.set_setpoint(setpoint(1));
        link.set_setpoint(setpoint(2));
        let sp = link.poll_setpoint(ms(0)).unwrap();
        assert_eq!(sp.data(), setpoint(2).data());
        assert_eq!(link.stats(ms(0)).totals.setpoints_superseded, 1);
        link.on_ack(ms(0), &AckInfo::new(&empty_ack(&link)));
        assert_eq!(link.poll_setpoint(ms(0)), None, "nothing stale left");
        assert_eq!(link.pending_setpoint(), None);
    }

    #[test]
    fn lost_setpoint_is_replaced_by_newer_one_then_confirmed() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        link.set_setpoint(setpoint(1));
        let old = link.poll_setpoint(ms(0)).unwrap();
        link.on_no_ack(ms(1));
        link.set_setpoint(setpoint(2));
        // The stale setpoint is not resent: the newer goes out with the same bits...
        let newer = link.poll_background(ms(1)).unwrap();
        assert_eq!(newer.data(), setpoint(2).data());
        assert_eq!(newer.header(), old.header());
        link.on_ack(ms(2), &AckInfo::new(&empty_ack(&link)));
        // ...and, since the nRF may have dropped it as a duplicate of the stale one, once more
        // with fresh bits.
        let copy = link.poll_background(ms(2)).unwrap();
        assert_eq!(copy.data(), setpoint(2).data());
        assert_ne!(copy.header(), old.header());
        link.on_ack(ms(3), &AckInfo::new(&empty_ack(&link)));
        assert_eq!(link.stats(ms(3)).totals.setpoint_confirm_copies, 1);
        // Then only polling.
        assert!(link.poll_background(ms(3)).unwrap().is_null());
    }

    #[test]
    fn lost_setpoint_without_newer_is_resent_identically() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        link.set_setpoint(setpoint(1));
        let first = link.poll_setpoint(ms(0)).unwrap();
        link.on_no_ack(ms(1));
        let again = link.poll_background(ms(1)).unwrap();
        assert_eq!(again, first);
        link.on_ack(ms(2), &AckInfo::new(&empty_ack(&link)));
        assert_eq!(link.stats(ms(2)).totals.setpoint_confirm_copies, 0);
        assert!(link.poll_background(ms(2)).unwrap().is_null());
    }

    #[test]
    fn reliable_packet_waits_until_the_held_bit_is_resolved() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        // A null poll loses its ack; a reliable packet must not reuse its bit.
        let null = link.poll_background(ms(0)).unwrap();
        link.on_no_ack(ms(1));
        link.queue(reliable(1)).unwrap();
        assert_eq!(link.poll_background(ms(1)).unwrap(), null);
        link.on_ack(ms(2), &AckInfo::new(&empty_ack(&link)));
        let r = link.poll_background(ms(2)).unwrap();
        assert_eq!(r.data(), reliable(1).data());
        assert_ne!(r.header().link_bits() >> 1, null.header().link_bits() >> 1);
    }

    #[test]
    fn queue_is_bounded() {
        let config = LinkConfig {
            reliable_queue_len: 2,
            ..LinkConfig::default()
        };
        let mut link = Link::new(config, ms(0));
        link.queue(reliable(1)).unwrap();
        link.queue(reliable(2)).unwrap();
        assert_eq!(link.queue(reliable(3)), Err(QueueFull(reliable(3))));
    }

    #[test]
    fn polling_backs_off_after_consecutive_empty_acks() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        let mut now = ms(0);
        for i in 0..10 {
            assert_eq!(link.next_deadline(), Some(now), "flat out, round {i}");
            link.poll_background(now).unwrap();
            now += Duration::from_micros(500);
            link.on_ack(now, &AckInfo::new(&empty_ack(&link)));
        }
        // Ten empty acks: the next poll waits 10 ms.
        let due = now + Duration::from_millis(10);
        assert_eq!(link.next_deadline(), Some(due));
        assert_eq!(link.poll_background(now), None);
        assert_eq!(
            link.poll_background(Timestamp::from_nanos(due.as_nanos() - 1)),
            None
        );
        // Reliable traffic is not held back by idle polling.
        link.queue(reliable(1)).unwrap();
        assert_eq!(link.next_deadline(), Some(now));
        link.poll_background(now).unwrap();
        now += Duration::from_micros(500);
        link.on_ack(now, &AckInfo::new(&empty_ack(&link)));
        assert_eq!(link.next_deadline(), Some(now + Duration::from_millis(10)));
        let at = now + Duration::from_millis(10);
        assert!(link.poll_background(at).unwrap().is_null());
        // Data arrives: flat out again.
        let d = link.sequence_bits().1;
        // Console text on port 0 channel 0, with the expected down bit.
        link.on_ack(at, &AckInfo::new(&[d << 2, b'a']));
        assert_eq!(link.next_deadline(), Some(at));
    }

    #[test]
    fn failing_link_paces_background_traffic() {
        let mut link = handshaken(LinkConfig::default(), ms(0));
        link.queue(reliable(1)).unwrap();
        let mut now = ms(0);
        for _ in 0..10 {
            link.poll_background(now).unwrap();
            now += Duration::from_millis(2);
            link.on_no_ack(now);
        }
        assert_eq!(link.stats(now).consecutive_failures, 10);
        assert_eq!(link.poll_background(now), None);
        assert_eq!(link.next_deadline(), Some(now + Duration::from_millis(10)));
        // Setpoints are never paced; the setpoint slot carries the reliable resend.
        link.set_setpoint(setpoint(1));
        let p = link.poll_setpoint(now).unwrap();
        assert_eq!(p.data(), reliable(1).data());
    }

    #[test]
    fn link_lost_after_configured_silence_and_recovers() {
        let config = LinkConfig {
            link_lost_after: Duration::from_millis(300),
            ..LinkConfig::default()
        };
        let mut link = handshaken(config, ms(0));
        link.poll_background(ms(0)).unwrap();
        link.on_ack(ms(5), &AckInfo::new(&empty_ack(&link)));
        let mut now = ms(5);
        while now < ms(304) {
            now += Duration::from_millis(1);
            if let Some(_p) = link.poll_background(now) {
                link.on_no_ack(now);
            }
            assert_eq!(link.state(), LinkState::Connected, "at {now:?}");
        }
        link.tick(ms(305));
        assert_eq!(link.state(), LinkState::Lost { since: ms(5) });
        assert_eq!(
            events(&mut link),
            vec![LinkEvent::Lost {
                since: ms(5),
                detected_at: ms(305),
                reason: LostReason::Silence(Duration::from_millis(300)),
            }]
        );
        // Reported once.
        link.tick(ms(400));
        assert!(link.poll_background(ms(400)).is_some());
        link.on_no_ack(ms(401));
        assert_eq!(events(&mut link), vec![]);
        // An ack recovers, and the handshake runs again (the Crazyflie may have rebooted).
        link.poll_background(ms(420)).unwrap();
        link.on_ack(ms(421), &AckInfo::new(&[0xF7]));
        assert_eq!(link.state(), LinkState::Connected);
        assert_eq!(
            events(&mut link),
            vec![LinkEvent::Recovered {
                at: ms(421),
                silent_for: Duration::from_millis(416)
            }]
        );
        assert_eq!(
            link.poll_background(ms(421)).unwrap().to_vec(),
            SAFELINK_ENABLE
        );
        link.on_ack(ms(422), &AckInfo::new(&SAFELINK_ENABLE));
        assert_eq!(events(&mut link), vec![LinkEvent::SafelinkEnabled]);
        assert_eq!(link.sequence_bits(), (0, 0));
    }

    #[test]
    fn reliable_packet_is_not_resent_after_recovery_and_fallback() {
        // Regression: a lost ack held the bit, the link was lost, the resend's ack recovered
        // it, and the re-handshake then fell back to plain mode.
        let mut link = handshaken(LinkConfig::default(), ms(0));
        link.queue(reliable(1)).unwrap();
        link.poll_background(ms(0)).unwrap();
        link.on_no_ack(ms(1));
        link.tick(ms(1001));
        assert!(matches!(link.state(), LinkState::Lost { .. }));
        let r = link.poll_background(ms(1001)).unwrap();
        assert_eq!(r.data(), reliable(1).data());
        link.on_ack(ms(1002), &AckInfo::new(&[0xF3]));
        assert_eq!(link.reliable_len(), 0);
        for i in 0..10 {
            assert_eq!(
                link.poll_background(ms(1002 + i)).unwrap().to_vec(),
                SAFELINK_ENABLE
            );
            link.on_ack(ms(1002 + i), &AckInfo::new(&[0xF3]));
        }
        assert!(!link.safelink_active());
        let p = link.poll_background(ms(1020)).unwrap();
        assert!(
            p.is_null(),
            "the delivered reliable packet must not go out again: {p:?}"
        );
    }

    #[test]
    fn never_heard_link_is_lost_after_silence_from_creation() {
        let config = LinkConfig {
            safelink: false,
            ..LinkConfig::default()
        };
        let mut link = Link::new(config, ms(100));
        link.tick(ms(1099));
        assert_eq!(link.state(), LinkState::Connecting);
        link.tick(ms(1100));
        assert_eq!(link.state(), LinkState::Lost { since: ms(100) });
    }

    #[test]
    fn link_lost_before_connecting_still_reports_connected_once() {
        let mut link = Link::new(LinkConfig::default(), ms(0));
        let mut t = 0;
        while link.state() == LinkState::Connecting {
            t += 100;
            if link.poll_background(ms(t)).is_some() {
                link.on_no_ack(ms(t));
            }
        }
        assert_eq!(link.state(), LinkState::Lost { since: ms(0) });
        t += 100;
        link.poll_background(ms(t)).unwrap();
        link.on_ack(ms(t), &AckInfo::new(&[0xF3]));
        // Lost at 1 s, during the tenth handshake attempt, which then fails too.
        assert_eq!(
            events(&mut link),
            vec![
                LinkEvent::Lost {
                    since: ms(0),
                    detected_at: ms(1000),
                    reason: LostReason::Silence(Duration::from_secs(1)),
                },
                LinkEvent::SafelinkFallback {
                    reason: SafelinkFailure::NoAck { attempts: 10 }
                },
                LinkEvent::Recovered {
                    at: ms(1100),
                    silent_for: Duration::from_millis(1100)
                },
            ]
        );
        // The recovery starts a new handshake (the Crazyflie may have been off); the link is
        // connected once it is settled.
        assert_eq!(link.state(), LinkState::Connecting);
        assert_eq!(
            link.poll_background(ms(t)).unwrap().to_vec(),
            SAFELINK_ENABLE
        );
        link.on_ack(ms(t), &AckInfo::new(&SAFELINK_ENABLE));
        assert_eq!(link.state(), LinkState::Connected);
        assert_eq!(
            events(&mut link),
            vec![
                LinkEvent::SafelinkEnabled,
                LinkEvent::Connected { safelink: true }
            ]
        );
    }

    #[test]
    fn optional_cflib_failure_rule() {
        let config = LinkConfig {
            safelink: false,
            lost_after_failures: Some(100),
            ..LinkConfig::default()
        };
        let mut link = Link::new(config, ms(0));
        link.poll_background(ms(0)).unwrap();
        link.on_ack(ms(0), &AckInfo::new(&[]));
        for i in 0..100u64 {
            assert_eq!(link.state(), LinkState::Connected, "failure {i}");
            let t = Timestamp::from_micros(i * 100);
            link.set_setpoint(setpoint(i as u32));
            link.poll_setpoint(t).unwrap();
            link.on_no_ack(t);
        }
        assert!(matches!(link.state(), LinkState::Lost { .. }));
        assert!(matches!(
            events(&mut link).last(),
            Some(LinkEvent::Lost {
                reason: LostReason::Failures(100),
                ..
            })
        ));
    }

    #[test]
    fn stats_over_the_window() {
        let config = LinkConfig {
            safelink: false,
            ..LinkConfig::default()
        };
        let mut link = Link::new(config, ms(0));
        // (sent at, answered at, retries, power detector, rssi, payload)
        type Answer = Option<(u8, bool, Option<i16>, &'static [u8])>;
        let script: [(u64, u64, Answer); 5] = [
            (0, 1, Some((0, true, Some(-40), &[0x00, b'a', b'b']))),
            (10, 12, Some((1, true, None, &[0xF3]))),
            (20, 23, Some((3, false, Some(-60), &[]))),
            (30, 40, None),
            (50, 54, Some((1, false, None, &[0x52, 9]))),
        ];
        for (sent, answered, ack) in script {
            link.poll_background(ms(sent)).unwrap();
            match ack {
                Some((retries, power_detector, rssi_dbm, payload)) => {
                    link.on_ack(
                        ms(answered),
                        &AckInfo {
                            retries,
                            power_detector,
                            rssi_dbm,
                            payload,
                        },
                    );
                }
                None => link.on_no_ack(ms(answered)),
            }
        }
        let s = link.stats(ms(60));
        assert_eq!((s.sent, s.acked), (5, 4));
        assert_eq!(s.ack_rate, Some(0.8));
        assert_eq!(s.retries_mean, Some(5.0 / 4.0));
        assert_eq!(s.retries_max, 3);
        assert_eq!(&s.retries_histogram[..4], &[1, 2, 0, 1]);
        assert_eq!(s.power_detector_ratio, Some(0.5));
        assert_eq!(s.rssi_last_dbm, Some(-60));
        assert_eq!(s.rssi_mean_dbm, Some(-50.0));
        let lat = s.latency.unwrap();
        assert_eq!(lat.min, Duration::from_millis(1));
        assert_eq!(lat.max, Duration::from_millis(4));
        assert_eq!(lat.mean, Duration::from_micros(2500));
        assert_eq!(lat.p99, Duration::from_millis(4));
        assert_eq!((s.downlink_packets, s.downlink_bytes), (2, 5));
        assert_eq!(s.consecutive_failures, 0);
        assert_eq!(s.totals.sent, 5);
        // The window slides: 1 s after the third answer, only the last two remain.
        let s = link.stats(ms(1023));
        assert_eq!((s.sent, s.acked), (2, 1));
        let s = link.stats(ms(2000));
        assert_eq!((s.sent, s.ack_rate, s.latency), (0, None, None));
        assert_eq!(s.totals.acked, 4);
    }

    #[test]
    fn p99_uses_nearest_rank() {
        let config = LinkConfig {
            safelink: false,
            ..LinkConfig::default()
        };
        let mut link = Link::new(config, ms(0));
        // 200 acks with round trips 1..=200 µs: p99 is the 198th smallest.
        let mut now = ms(0);
        for i in 1..=200u64 {
            link.poll_background(now).unwrap();
            now += Duration::from_micros(i);
            link.on_ack(now, &AckInfo::new(&[0x00, 1]));
        }
        let lat = link.stats(now).latency.unwrap();
        assert_eq!(lat.p99, Duration::from_micros(198));
        assert_eq!(lat.min, Duration::from_micros(1));
        assert_eq!(lat.max, Duration::from_micros(200));
    }

    // ---- two-party test against a model of the nRF side ----

    /// What the nRF last put in an ack (nrf-firmware: src/esb.c `lastSentPacket`).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    enum LastSent {
        EmptyAck,
        Service,
        Queue,
    }

    /// The Crazyflie's radio chip, following esb.c's receive handler and `setupTx`.
    #[derive(Debug)]
    struct NrfModel {
        has_safelink: bool,
        curr_up: u8,
        curr_down: u8,
        txq: VecDeque<Vec<u8>>,
        last: LastSent,
        service: Option<Vec<u8>>,
        empty_ack: Vec<u8>,
        /// packets forwarded to the STM32
        forwarded: Vec<Vec<u8>>,
        seen_normal_packet: bool,
    }

    impl NrfModel {
        fn new() -> Self {
            NrfModel {
                has_safelink: false,
                curr_up: 1,
                curr_down: 1,
                txq: VecDeque::new(),
                last: LastSent::EmptyAck,
                service: None,
                empty_ack: vec![0xF7],
                forwarded: Vec::new(),
                seen_normal_packet: false,
            }
        }

        /// One received radio packet; returns the ack payload.
        fn receive(&mut self, pkt: &[u8]) -> Vec<u8> {
            if pkt.len() == 3 && pkt[0] & 0xF3 == 0xF3 && pkt[1] == 0x05 {
                self.has_safelink = pkt[2] != 0;
                self.service = Some(pkt.to_vec());
                let ack = self.setup_tx(false);
                self.curr_down = 1;
                self.curr_up = 1;
                return ack;
            }
            self.seen_normal_packet = true;
            let h = pkt[0];
            if !self.has_safelink || (h & 0x08) != self.curr_up << 3 {
                self.forwarded.push(pkt.to_vec());
                self.curr_up ^= 1;
            }
            if !self.has_safelink || (h & 0x04) != self.curr_down << 2 {
                self.curr_down ^= 1;
                self.setup_tx(false)
            } else {
                self.setup_tx(true)
            }
        }

        fn setup_tx(&mut self, retry: bool) -> Vec<u8> {
            if retry {
                return match self.last {
                    LastSent::EmptyAck => self.empty_ack.clone(),
                    LastSent::Service => self.service.clone().unwrap_or_default(),
                    LastSent::Queue => self.txq.front().cloned().unwrap_or_default(),
                };
            }
            if self.last != LastSent::EmptyAck {
                // The firmware also does this after a service packet (see the module docs).
                self.txq.pop_front();
            }
            if self.last == LastSent::Service {
                self.service = None;
            }
            if let Some(s) = &self.service {
                self.last = LastSent::Service;
                return s.clone();
            }
            if let Some(front) = self.txq.front_mut() {
                if self.has_safelink {
                    front[0] = (front[0] & 0xF3) | self.curr_down << 2;
                }
                self.last = LastSent::Queue;
                return front.clone();
            }
            self.empty_ack = vec![0xF3 | self.curr_down << 2];
            self.last = LastSent::EmptyAck;
            self.empty_ack.clone()
        }
    }

    /// splitmix64: a tiny deterministic generator for the air.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        fn chance(&mut self, p: f64) -> bool {
            ((self.next() >> 11) as f64 / (1u64 << 53) as f64) < p
        }
    }

    struct Air {
        rng: Rng,
        uplink_loss: f64,
        ack_loss: f64,
    }

    /// One dongle transaction: up to 4 tries (ARC 3), each of which may be lost on the way up
    /// or have its ack lost on the way down.
    fn transact(
        link: &mut Link,
        nrf: &mut NrfModel,
        air: &mut Air,
        now: Timestamp,
        pkt: Packet,
    ) -> Option<Packet> {
        let bytes = pkt.to_vec();
        for retries in 0..4u8 {
            if air.rng.chance(air.uplink_loss) {
                continue;
            }
            let payload = nrf.receive(&bytes);
            if air.rng.chance(air.ack_loss) {
                continue;
            }
            let info = AckInfo {
                retries,
                power_detector: true,
                rssi_dbm: None,
                payload: &payload,
            };
            return link.on_ack(now, &info);
        }
        link.on_no_ack(now);
        None
    }

    fn seq_of(p: &[u8]) -> u32 {
        u32::from_le_bytes([p[1], p[2], p[3], p[4]])
    }

    fn run_two_party(seed: u64, uplink_loss: f64, ack_loss: f64) -> Result<(), TestCaseError> {
        let config = LinkConfig {
            link_lost_after: Duration::from_secs(3600),
            // The nRF answers a retried handshake with something else every other time.
            handshake_attempts: 60,
            ..LinkConfig::default()
        };
        let mut link = Link::new(config, Timestamp::ZERO);
        let mut nrf = NrfModel::new();
        let mut air = Air {
            rng: Rng(seed),
            uplink_loss,
            ack_loss,
        };
        let mut traffic = Rng(seed ^ 0xA5A5);
        let mut timing = Rng(seed ^ 0x5A5A);
        let (mut next_reliable, mut next_down, mut next_sp) = (0u32, 0u32, 0u32);
        let mut delivered_down = Vec::new();
        const ACTIVE_TICKS: u64 = 200;
        for tick in 0..ACTIVE_TICKS + 400 {
            let active = tick < ACTIVE_TICKS;
            if !active {
                air.uplink_loss = 0.0;
                air.ack_loss = 0.0;
            }
            if active && traffic.chance(0.7) {
                link.set_setpoint(setpoint(next_sp));
                next_sp += 1;
            }
            // Bursts of up to 16 packets up and 6 down keep queues backed up across ticks.
            let bursts = traffic.next();
            for _ in 0..(bursts % 17) {
                if active && link.queue(reliable(next_reliable)).is_ok() {
                    next_reliable += 1;
                }
            }
            // The nRF's one-packet loss right after its service reply is a firmware property;
            // generate downlink data only once it has passed.
            for _ in 0..((bursts >> 8) % 7) {
                if active && nrf.seen_normal_packet && nrf.txq.len() < 15 {
                    let mut p = vec![0x5E];
                    p.extend_from_slice(&next_down.to_le_bytes());
                    nrf.txq.push_back(p);
                    next_down += 1;
                }
            }
            let tick_start = Timestamp::from_millis(tick * 10);
            let tick_end = tick_start + Duration::from_millis(10);
            let mut now = tick_start;
            let mut handle = |link: &mut Link, now: Timestamp, p: Packet| {
                if let Some(d) = transact(link, &mut nrf, &mut air, now, p) {
                    prop_assert_eq!(d.header().link_bits(), 0);
                    if d.port() == 5 {
                        delivered_down.push(seq_of(&d.to_vec()));
                    }
                }
                Ok(())
            };
            if let Some(p) = link.poll_setpoint(now) {
                now += Duration::from_micros(300 + timing.next() % 1000);
                handle(&mut link, now, p)?;
            }
            while now < tick_end {
                // The control loop may also replace the setpoint mid-tick.
                if active && timing.chance(0.1) {
                    link.set_setpoint(setpoint(next_sp));
                    next_sp += 1;
                }
                let Some(p) = link.poll_background(now) else {
                    break;
                };
                now += Duration::from_micros(300 + timing.next() % 1000);
                handle(&mut link, now, p)?;
            }
            if link.pending_setpoint().is_none() && !link.awaiting_answer() && next_sp > 0 {
                // Whenever the link is done with setpoints, the newest one is in force.
                let newest = nrf
                    .forwarded
                    .iter()
                    .rev()
                    .find(|p| p[0] >> 4 == 3)
                    .map(|p| seq_of(p));
                prop_assert_eq!(newest, Some(next_sp - 1), "tick {}", tick);
            }
            if !active
                && link.reliable_len() == 0
                && nrf.txq.is_empty()
                && link.pending_setpoint().is_none()
            {
                break;
            }
        }
        prop_assert!(link.safelink_active());
        let lost = matches!(link.state(), LinkState::Lost { .. });
        prop_assert!(!lost);
        let up_reliable: Vec<u32> = nrf
            .forwarded
            .iter()
            .filter(|p| p[0] >> 4 == 2)
            .map(|p| seq_of(p))
            .collect();
        prop_assert_eq!(up_reliable, (0..next_reliable).collect::<Vec<_>>());
        prop_assert_eq!(delivered_down, (0..next_down).collect::<Vec<_>>());
        let sps: Vec<u32> = nrf
            .forwarded
            .iter()
            .filter(|p| p[0] >> 4 == 3)
            .map(|p| seq_of(p))
            .collect();
        prop_assert!(
            sps.windows(2).all(|w| w[0] <= w[1]),
            "stale setpoint after newer: {:?}",
            sps
        );
        if next_sp > 0 {
            prop_assert_eq!(sps.last().copied(), Some(next_sp - 1));
        }
        Ok(())
    }

    #[test]
    fn two_party_without_loss() {
        run_two_party(1, 0.0, 0.0).unwrap();
    }

    #[test]
    fn two_party_with_heavy_ack_loss() {
        run_two_party(7, 0.1, 0.45).unwrap();
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn two_party_exactly_once_under_random_loss(
            seed in any::<u64>(),
            uplink_loss in 0.0f64..0.4,
            ack_loss in 0.0f64..0.4,
        ) {
            run_two_party(seed, uplink_loss, ack_loss)?;
        }

        #[test]
        fn arbitrary_answers_never_panic(
            safelink in any::<bool>(),
            answers in proptest::collection::vec(
                proptest::option::of(proptest::collection::vec(any::<u8>(), 0..33)),
                0..200,
            ),
        ) {
            let config = LinkConfig { safelink, handshake_attempts: 3, ..LinkConfig::default() };
            let mut link = Link::new(config, Timestamp::ZERO);
            let mut now = Timestamp::ZERO;
            for (i, a) in answers.iter().enumerate() {
                now += Duration::from_millis(1);
                if i % 7 == 0 {
                    link.set_setpoint(setpoint(i as u32));
                }
                if i % 5 == 0 {
                    let _ = link.queue(reliable(i as u32));
                }
                let p = link.poll_setpoint(now).or_else(|| link.poll_background(now));
                if p.is_none() {
                    prop_assert!(link.next_deadline().is_some());
                    continue;
                }
                match a {
                    Some(payload) => {
                        if let Some(d) = link.on_ack(now, &AckInfo::new(payload)) {
                            prop_assert_eq!(d.header().link_bits(), 0);
                        }
                    }
                    None => link.on_no_ack(now),
                }
                let s = link.stats(now);
                prop_assert!(s.acked <= s.sent);
            }
        }
    }
}
