//! An emulated Crazyradio: a [`UsbBackend`] that answers like the firmware and carries packets
//! over a simulated air to registered [`Peer`]s.
//!
//! The PA personality follows crazyradio-firmware: firmware/src/main.c (`handleUsbVendorSetup`,
//! `legacyRun`) and firmware/src/radio.c request by request, including what it ignores:
//!
//! * SET_RADIO_CHANNEL takes the low byte of wValue and ignores values above 125;
//!   SET_DATA_RATE ignores values >= 3; SET_RADIO_POWER keeps the low two bits
//!   (`radioSetPower` masks with 0x03, it does not ignore); SET_RADIO_ARC keeps the low byte
//!   and uses its low four bits (`radioUpdateRetr` masks, so 16 means 0 retries).
//! * SET_RADIO_ADDRESS stalls unless wLength is exactly 5. (Protocol reference §1.2 says
//!   "stalls if wLength < 3 or > 5"; every stored version of main.c tests `!= 5`, so we do.)
//! * Unknown requests stall (`usbDismissSetup`); the 0x30.. raw register requests are not in
//!   main.c and stall too. Setters sent as IN requests are executed, as main.c does not look
//!   at bmRequestType except for CHANNEL_SCANN and SET_MODE.
//! * Ack enabled: one IN answer per OUT, `[status][ack payload]`, the single byte 0x00 when
//!   no ack came; OUT longer than 32 bytes is cut to 32. Ack disabled: no IN at all, and from
//!   99.55 on an OUT longer than 32 bytes is sent as two packets of len/2 bytes.
//! * Continuous carrier: the firmware stops taking bulk OUT; the first OUT fills the
//!   endpoint buffer (accepted), later ones time out, and the held packet is sent once the
//!   carrier goes off.
//! * START_SCAN_CHANNELS / GET_SCAN_CHANNELS as the firmware: every 2nd channel at 2M, stop
//!   capped at 125, at most 63 results, channel left on the last scanned one.
//!
//! The Crazyradio 2.0 personality follows crazyradio2-firmware: src/legacy_usb.c (the
//! version with inline and sniffer modes):
//!
//! * Setters with a wrong wLength are ignored rather than stalled; SET_RADIO_CHANNEL,
//!   SET_RADIO_ADDRESS, a valid SET_DATA_RATE and ACK_ENABLE end inline mode.
//! * Channels above 100 and 250K are accepted, but nothing is transmitted and the answer is
//!   0x00, even with ack disabled. ARD is ignored; ARC keeps its low four bits; power is
//!   clamped to 3.
//! * A 64-byte USB packet means "more follows": the firmware reassembles up to 128 bytes
//!   until a shorter packet, so a transfer of exactly 64 bytes waits for the next one.
//! * An unread classic answer stays and newer ones are lost (`usb_write` on a busy endpoint
//!   fails); inline answers wait in a queue of 10. The PA instead overwrites.
//! * Firmware scan: every channel (no 2M stride, no 100 cap), at most 32 results.
//! * From 5.1 (an assumption for all but inline mode): SET_INLINE_MODE (value 2 from 5.3,
//!   larger values stall), SET_RADIO_MODE (0 or 1, larger values stall; sniffer mode is not
//!   emulated: bulk OUT is dropped), SET_SNIFFER_ADDRESS (ignored), GET_SNIFFER_DROP_COUNT
//!   (0), SET_PACKET_LOSS_SIMULATION (sets this dongle's loss probabilities).
//! * With the continuous carrier on, it is assumed to transmit nothing and to answer as for
//!   unsupported settings (the source does not say).
//!
//! Time: every transfer spends its configured duration on the [`Clock`] ([`Timing`]), so a
//! dry run's radio capacity matches the air. Packet and ack loss are drawn from a seeded
//! SplitMix64, so a run is reproducible.
//!
//! Simplifications, stated: PA command mode and PRX mode (SET_MODE 1, 2) accept bulk OUT and
//! answer nothing; several peers on one address all receive and the first one's ack wins
//! (no collisions); every received copy of a retransmitted packet reaches the peer (the
//! Crazyflie's safelink bits exist to filter those).

use crate::crazyradio::{MAX_PAYLOAD, Target, request};
use crate::types::{Address, DataRate, MAX_CHANNEL};
use crate::usb::{CRAZYRADIO_PID, CRAZYRADIO_VID, DeviceInfo, EP_IN, EP_OUT, UsbBackend, UsbError};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use streamline_core::{Clock, Timestamp};

/// A radio on the simulated air that can receive packets and answer with an ack.
///
/// The air is not locked during `on_packet`, so a peer may move itself on the [`Air`]; it
/// must not call into the dongle that is transmitting (that dongle is mid-transfer).
pub trait Peer: Send {
    /// A packet arrived at `now`. `broadcast` is true for the broadcast address, where the
    /// reply is ignored (Crazyflies never ack broadcasts). Return `None` to not ack (e.g. a
    /// radio-silent or powered-off Crazyflie), or the ack with its payload.
    fn on_packet(&mut self, now: Timestamp, payload: &[u8], broadcast: bool) -> Option<AckReply>;
}

/// A peer shared between the air and its owner (the simulator keeps a clone).
pub type SharedPeer = Arc<Mutex<dyn Peer>>;

/// An ack as a peer sends it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AckReply {
    payload: [u8; MAX_PAYLOAD],
    len: u8,
    /// Signal strength of the ack at the dongle, dBm (default -40; the power detector bit is
    /// set above -64 dBm).
    pub rssi_dbm: i16,
}

impl AckReply {
    /// Signal strength used when the peer does not say, dBm.
    pub const DEFAULT_RSSI_DBM: i16 = -40;

    /// An ack carrying `payload`; bytes beyond 32 are dropped, as the radio would.
    pub fn new(payload: &[u8]) -> AckReply {
        let mut buf = [0; MAX_PAYLOAD];
        let n = payload.len().min(MAX_PAYLOAD);
        if let (Some(dst), Some(src)) = (buf.get_mut(..n), payload.get(..n)) {
            dst.copy_from_slice(src);
        }
        AckReply {
            payload: buf,
            len: n as u8,
            rssi_dbm: Self::DEFAULT_RSSI_DBM,
        }
    }

    /// An ack without payload.
    pub fn empty() -> AckReply {
        AckReply::new(&[])
    }

    /// The same ack at another signal strength, dBm.
    pub fn with_rssi(mut self, rssi_dbm: i16) -> AckReply {
        self.rssi_dbm = rssi_dbm;
        self
    }

    /// The ack payload.
    pub fn payload(&self) -> &[u8] {
        self.payload.get(..usize::from(self.len)).unwrap_or(&[])
    }
}

/// Handle of a registered peer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PeerId(u64);

struct PeerSlot {
    id: PeerId,
    at: Target,
    peer: SharedPeer,
}

#[derive(Default)]
struct AirInner {
    next_id: u64,
    peers: Vec<PeerSlot>,
}

/// The simulated air: peers keyed by (channel, data rate, address). Clones share it, so
/// several dongles and the simulator see the same air.
#[derive(Clone, Default)]
pub struct Air {
    inner: Arc<Mutex<AirInner>>,
}

impl std::fmt::Debug for Air {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Air")
            .field("peers", &self.lock().peers.len())
            .finish()
    }
}

fn lock<T: ?Sized>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A peer that panicked must not take the whole emulation down with poisoning.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Air {
    /// An empty air.
    pub fn new() -> Air {
        Air::default()
    }

    fn lock(&self) -> MutexGuard<'_, AirInner> {
        lock(&self.inner)
    }

    /// Put `peer` on the air at `at`.
    pub fn add_peer(&self, at: Target, peer: SharedPeer) -> PeerId {
        let mut inner = self.lock();
        inner.next_id += 1;
        let id = PeerId(inner.next_id);
        inner.peers.push(PeerSlot { id, at, peer });
        id
    }

    /// Take a peer off the air; false if it was not there.
    pub fn remove_peer(&self, id: PeerId) -> bool {
        let mut inner = self.lock();
        let before = inner.peers.len();
        inner.peers.retain(|p| p.id != id);
        inner.peers.len() != before
    }

    /// Move a peer (e.g. a Crazyflie told to change channel); false if it is not there.
    pub fn move_peer(&self, id: PeerId, at: Target) -> bool {
        let mut inner = self.lock();
        match inner.peers.iter_mut().find(|p| p.id == id) {
            Some(slot) => {
                slot.at = at;
                true
            }
            None => false,
        }
    }

    /// Number of peers on the air.
    pub fn peer_count(&self) -> usize {
        self.lock().peers.len()
    }

    /// Deliver one radio packet; returns the first ack (never for broadcasts). The matching
    /// peers are gathered into `scratch` (reused, so no allocation once warm) and called with
    /// the air unlocked: a peer holding its own lock while it calls the air cannot deadlock
    /// against a transmitting dongle.
    fn deliver(
        &self,
        scratch: &mut Vec<SharedPeer>,
        channel: u8,
        rate: DataRate,
        address: Address,
        now: Timestamp,
        payload: &[u8],
    ) -> Option<AckReply> {
        let broadcast = address == Address::BROADCAST;
        scratch.clear();
        scratch.extend(
            self.lock()
                .peers
                .iter()
                .filter(|p| {
                    p.at.channel == channel
                        && p.at.rate == rate
                        && (broadcast || p.at.address == address)
                })
                .map(|p| p.peer.clone()),
        );
        let mut reply = None;
        for peer in scratch.drain(..) {
            let r = lock(&*peer).on_packet(now, payload, broadcast);
            if !broadcast && reply.is_none() {
                reply = r;
            }
        }
        reply
    }
}

/// A test peer: echoes CRTP echo-port packets (port 15 channel 0) in its ack, answers the
/// safelink request `FF 05 xx` with the same bytes as the Crazyflie's nRF51 does
/// (crazyflie2-nrf-firmware: src/esb.c), and acks everything else with the empty-ack marker
/// `F3` (a Crazyflie with nothing queued).
#[derive(Debug, Clone, Default)]
pub struct EchoPeer {
    /// Unicast packets received (each retransmitted copy counts).
    pub received: u64,
    /// Broadcast packets received.
    pub broadcasts: u64,
    /// When true the peer hears but never acks (radio-silent).
    pub silent: bool,
    /// Every payload received, in order (the first [`EchoPeer::LOG_LIMIT`] of them, so a
    /// long benchmark does not grow it without bound).
    pub log: Vec<Vec<u8>>,
}

impl EchoPeer {
    /// Most payloads kept in [`EchoPeer::log`].
    pub const LOG_LIMIT: usize = 65_536;

    /// A fresh peer.
    pub fn new() -> EchoPeer {
        EchoPeer::default()
    }

    /// A fresh peer wrapped for [`Air::add_peer`], plus a typed handle to inspect it.
    pub fn shared() -> (Arc<Mutex<EchoPeer>>, SharedPeer) {
        let p = Arc::new(Mutex::new(EchoPeer::new()));
        let dynp: SharedPeer = p.clone();
        (p, dynp)
    }
}

impl Peer for EchoPeer {
    fn on_packet(&mut self, _now: Timestamp, payload: &[u8], broadcast: bool) -> Option<AckReply> {
        if self.log.len() < Self::LOG_LIMIT {
            self.log.push(payload.to_vec());
        }
        if broadcast {
            self.broadcasts += 1;
            return None;
        }
        self.received += 1;
        if self.silent {
            return None;
        }
        match payload {
            [h, ..] if h & 0xF3 == 0xF0 => Some(AckReply::new(payload)),
            [0xFF, 0x05, _] => Some(AckReply::new(payload)),
            _ => Some(AckReply::new(&[0xF3])),
        }
    }
}

/// Which firmware the emulated dongle imitates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Personality {
    /// Crazyradio PA with this bcdDevice (e.g. 0x9955, or 0x0053 for release 0.53).
    CrazyradioPa {
        /// Reported bcdDevice.
        bcd_device: u16,
    },
    /// Crazyradio 2.0 compatible protocol with this bcdDevice (e.g. 0x0504).
    Crazyradio2 {
        /// Reported bcdDevice.
        bcd_device: u16,
    },
}

impl Personality {
    /// A PA on the current master firmware, 99.55.
    pub const PA: Personality = Personality::CrazyradioPa { bcd_device: 0x9955 };
    /// A Crazyradio 2.0 on firmware 5.4.
    pub const CR2: Personality = Personality::Crazyradio2 { bcd_device: 0x0504 };

    /// Reported bcdDevice.
    pub const fn bcd_device(self) -> u16 {
        match self {
            Personality::CrazyradioPa { bcd_device } | Personality::Crazyradio2 { bcd_device } => {
                bcd_device
            }
        }
    }

    fn is_cr2(self) -> bool {
        matches!(self, Personality::Crazyradio2 { .. })
    }

    /// Order BCD versions the way the driver does, so 0x9955 > 0x0504 is not asked here.
    fn at_least(self, bcd: u16) -> bool {
        crate::crazyradio::FirmwareVersion::from_bcd(self.bcd_device())
            >= crate::crazyradio::FirmwareVersion::from_bcd(bcd)
    }
}

/// Time each transfer spends on the clock. Zero durations are allowed (as-fast-as-possible
/// runs that still count packets).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Timing {
    /// One control request (default 1 ms: "about 1 ms" per setup transaction,
    /// crazyradio-firmware: docs/functional-areas/usb_radio_protocol.md).
    pub control: Duration,
    /// One bulk OUT with its IN answer and first radio attempt (default 1 ms: one USB
    /// full-speed frame each way caps a ping-pong dongle near 1000 packets/s, the top of the
    /// few hundred to ~1000 packets/s of protocol reference §6).
    pub bulk: Duration,
    /// Each retransmission; `None` (default) uses the PA's effective ARD (250 us steps,
    /// crazyradio-firmware: firmware/src/radio.c) and 500 us on a Crazyradio 2.0, which ignores
    /// ARD (an assumption: its ESB retry delay is not documented).
    pub retry: Option<Duration>,
}

impl Default for Timing {
    fn default() -> Self {
        Timing {
            control: Duration::from_millis(1),
            bulk: Duration::from_millis(1),
            retry: None,
        }
    }
}

impl Timing {
    /// No time spent at all.
    pub const ZERO: Timing = Timing {
        control: Duration::ZERO,
        bulk: Duration::ZERO,
        retry: Some(Duration::ZERO),
    };
}

/// Configuration of an emulated dongle.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatedConfig {
    /// Firmware imitated (default [`Personality::PA`]).
    pub personality: Personality,
    /// Transfer durations.
    pub timing: Timing,
    /// Probability that one radio attempt is lost before the peer hears it, 0..=1.
    pub packet_loss: f64,
    /// Probability that the peer's ack is lost on the way back, 0..=1.
    pub ack_loss: f64,
    /// Seed of the loss generator.
    pub seed: u64,
    /// Record every transfer for [`EmulatedDongle::take_transfer_log`] (default true; turn off
    /// for long runs).
    pub record_transfers: bool,
    /// Serial number string reported in [`EmulatedDongle::device_info`].
    pub serial: String,
}

impl Default for EmulatedConfig {
    fn default() -> Self {
        EmulatedConfig {
            personality: Personality::PA,
            timing: Timing::default(),
            packet_loss: 0.0,
            ack_loss: 0.0,
            seed: 0,
            record_transfers: true,
            serial: "EMULATED0".to_string(),
        }
    }
}

/// Which USB transfer a log record is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransferKind {
    /// Vendor control request, host to device (bmRequestType 0x40).
    ControlOut,
    /// Vendor control request, device to host (bmRequestType 0xC0).
    ControlIn,
    /// Bulk OUT.
    BulkOut,
    /// Bulk IN.
    BulkIn,
}

/// One transfer as the dongle saw it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TransferRecord {
    /// Transfer type.
    pub kind: TransferKind,
    /// bRequest (control only, else 0).
    pub request: u8,
    /// wValue (control only, else 0).
    pub value: u16,
    /// wIndex (control only, else 0).
    pub index: u16,
    /// Endpoint (bulk only, else 0).
    pub endpoint: u8,
    /// Data sent (OUT) or returned (IN).
    pub data: Vec<u8>,
    /// Timeout the host passed.
    pub timeout: Duration,
    /// What the transfer returned.
    pub result: Result<usize, UsbError>,
}

/// Counters of what happened on the air.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AirStats {
    /// Radio attempts made (first tries and retransmissions, ack and no-ack).
    pub attempts: u64,
    /// Attempts lost before reaching a peer (packet loss).
    pub lost_packets: u64,
    /// Acks lost on the way back (ack loss).
    pub lost_acks: u64,
    /// Ack-enabled packets that got an ack.
    pub acked: u64,
    /// Ack-enabled packets that got none after all retries.
    pub not_acked: u64,
}

/// Radio state of the emulated dongle, as its firmware holds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DongleState {
    /// Channel the radio is tuned to.
    pub channel: u8,
    /// Data rate the radio uses.
    pub rate: DataRate,
    /// Radio address.
    pub address: Address,
    /// Power setting 0..=3.
    pub power: u8,
    /// Raw ARD byte as last set.
    pub ard: u8,
    /// Raw ARC byte as last set (the radio uses its low four bits).
    pub arc: u8,
    /// Waiting for acks.
    pub ack_enabled: bool,
    /// Continuous carrier on.
    pub cont_carrier: bool,
    /// PA SET_MODE value (0 legacy).
    pub mode: u8,
    /// Crazyradio 2.0 inline mode 0, 1, 2.
    pub inline: u8,
    /// Crazyradio 2.0: channel last requested (u8, as `state.channel` in legacy_usb.c).
    pub requested_channel: u8,
    /// Crazyradio 2.0: data rate value last requested (0 = 250K, not transmitted).
    pub requested_rate: u8,
    /// LAUNCH_BOOTLOADER was received: the dongle has left the bus.
    pub in_bootloader: bool,
}

impl DongleState {
    fn boot() -> DongleState {
        DongleState {
            channel: 2,
            rate: DataRate::Rate2M,
            address: Address::DEFAULT,
            power: 3,
            ard: 0xA0,
            arc: 3,
            ack_enabled: true,
            cont_carrier: false,
            mode: 0,
            inline: 0,
            requested_channel: 2,
            requested_rate: 2,
            in_bootloader: false,
        }
    }
}

/// Tiny SplitMix64 generator: deterministic, seeded, no dependency.
#[derive(Debug, Clone)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// True with probability `p`.
    fn chance(&mut self, p: f64) -> bool {
        if p.is_nan() || p <= 0.0 {
            return false;
        }
        let u = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        u < p
    }
}

/// Outcome of one packet on the air.
struct AirResult {
    acked: bool,
    retries: u8,
    reply: AckReply,
}

/// PA scan results at most (crazyradio-firmware: main.c MAX_SCANN_LENGTH).
const MAX_SCAN: usize = 63;
/// Crazyradio 2.0 scan results at most (`ESB_MAX_PAYLOAD_LENGTH`, assumed 32 as in every
/// ESB stack; its esb.h is not in our sources).
const MAX_SCAN_CR2: usize = 32;
const USB_PACKET: usize = 64;
/// Crazyradio 2.0 OUT reassembly buffer (`USB_ANSWER_MAX_LENGTH`).
const CR2_OUT_MAX: usize = 128;
/// Crazyradio 2.0 queued inline answers (`response_queue` depth).
const CR2_IN_QUEUE: usize = 10;

/// The emulated dongle.
pub struct EmulatedDongle {
    config: EmulatedConfig,
    clock: Arc<dyn Clock>,
    air: Air,
    rng: SplitMix64,
    state: DongleState,
    /// Unread IN answers, oldest first (only the Crazyradio 2.0's inline mode queues more
    /// than one).
    pending_in: VecDeque<([u8; USB_PACKET], usize)>,
    /// Crazyradio 2.0: OUT packets being reassembled (a 64-byte USB packet means "more
    /// follows" to its `crazyradio_out_cb`).
    accum: Option<([u8; CR2_OUT_MAX], usize)>,
    /// Crazyradio 2.0 sniffer mode (SET_RADIO_MODE 1): not emulated, bulk OUT is dropped.
    sniffer: bool,
    /// PA: OUT packet sitting in the endpoint buffer while the carrier is on.
    held_out: Option<([u8; USB_PACKET], usize)>,
    scan_result: [u8; MAX_SCAN],
    scan_len: usize,
    /// Time owed to the clock for the transfer in progress.
    owed: Duration,
    /// Reused list of the peers a packet reaches.
    scratch: Vec<SharedPeer>,
    log: Vec<TransferRecord>,
    stats: AirStats,
}

impl std::fmt::Debug for EmulatedDongle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EmulatedDongle")
            .field("personality", &self.config.personality)
            .field("state", &self.state)
            .field("stats", &self.stats)
            .finish()
    }
}

impl EmulatedDongle {
    /// A dongle in its boot state, spending time on `clock`, transmitting on `air`.
    pub fn new(config: EmulatedConfig, clock: Arc<dyn Clock>, air: Air) -> EmulatedDongle {
        EmulatedDongle {
            rng: SplitMix64(config.seed),
            config,
            clock,
            air,
            state: DongleState::boot(),
            pending_in: VecDeque::with_capacity(CR2_IN_QUEUE),
            accum: None,
            sniffer: false,
            held_out: None,
            scan_result: [0; MAX_SCAN],
            scan_len: 0,
            owed: Duration::ZERO,
            scratch: Vec::new(),
            log: Vec::new(),
            stats: AirStats::default(),
        }
    }

    /// Descriptor facts, as the real backend would report them.
    pub fn device_info(&self) -> DeviceInfo {
        DeviceInfo {
            vendor_id: CRAZYRADIO_VID,
            product_id: CRAZYRADIO_PID,
            bcd_device: self.config.personality.bcd_device(),
            serial: Some(self.config.serial.clone()),
            location: "emulated".to_string(),
        }
    }

    /// The air this dongle transmits on.
    pub fn air(&self) -> &Air {
        &self.air
    }

    /// Current firmware radio state.
    pub fn state(&self) -> DongleState {
        self.state
    }

    /// Air counters so far.
    pub fn stats(&self) -> AirStats {
        self.stats
    }

    /// The configuration.
    pub fn config(&self) -> &EmulatedConfig {
        &self.config
    }

    /// Change loss probabilities mid-run (e.g. to simulate interference).
    pub fn set_loss(&mut self, packet_loss: f64, ack_loss: f64) {
        self.config.packet_loss = packet_loss;
        self.config.ack_loss = ack_loss;
    }

    /// Every transfer since the last call, oldest first.
    pub fn take_transfer_log(&mut self) -> Vec<TransferRecord> {
        std::mem::take(&mut self.log)
    }

    fn record(&mut self, rec: TransferRecord) {
        if self.config.record_transfers {
            self.log.push(rec);
        }
    }

    fn pay(&mut self, d: Duration) {
        self.owed += d;
    }

    fn settle(&mut self) {
        let d = std::mem::take(&mut self.owed);
        if !d.is_zero() {
            self.clock.sleep(d);
        }
    }

    fn cr2(&self) -> bool {
        self.config.personality.is_cr2()
    }

    /// Delay of one retransmission.
    fn retry_delay(&self) -> Duration {
        if let Some(d) = self.config.timing.retry {
            return d;
        }
        if self.cr2() {
            return Duration::from_micros(500);
        }
        Duration::from_micros(250 * (u64::from(pa_ard_step(self.state.ard, self.state.rate)) + 1))
    }

    /// One radio packet with the radio's current settings.
    fn air_send(&mut self, payload: &[u8], want_ack: bool) -> AirResult {
        let payload = payload.get(..payload.len().min(MAX_PAYLOAD)).unwrap_or(&[]);
        let attempts = if want_ack {
            u32::from(self.state.arc & 0x0F) + 1
        } else {
            1
        };
        let start = self.clock.now() + self.owed;
        let retry = self.retry_delay();
        let mut elapsed = Duration::ZERO;
        for attempt in 0..attempts {
            if attempt > 0 {
                elapsed += retry;
            }
            self.stats.attempts += 1;
            if self.rng.chance(self.config.packet_loss) {
                self.stats.lost_packets += 1;
                continue;
            }
            let reply = self.air.deliver(
                &mut self.scratch,
                self.state.channel,
                self.state.rate,
                self.state.address,
                start + elapsed,
                payload,
            );
            if !want_ack {
                break;
            }
            if let Some(reply) = reply {
                if self.rng.chance(self.config.ack_loss) {
                    self.stats.lost_acks += 1;
                    continue;
                }
                self.stats.acked += 1;
                self.pay(elapsed);
                return AirResult {
                    acked: true,
                    retries: attempt.min(15) as u8,
                    reply,
                };
            }
        }
        if want_ack {
            self.stats.not_acked += 1;
        }
        self.pay(elapsed);
        AirResult {
            acked: false,
            retries: 0,
            reply: AckReply::empty(),
        }
    }

    /// Queue an IN answer with the personality's busy-endpoint behaviour: the PA overwrites
    /// an unread answer, the Crazyradio 2.0's direct `usb_write` fails on a busy endpoint (the
    /// new answer is lost), its inline answers wait in a queue of 10.
    fn post(&mut self, answer: &[u8]) {
        let mut buf = [0u8; USB_PACKET];
        let n = answer.len().min(USB_PACKET);
        if let (Some(d), Some(s)) = (buf.get_mut(..n), answer.get(..n)) {
            d.copy_from_slice(s);
        }
        if !self.cr2() {
            self.pending_in.clear();
        } else if self.state.inline != 0 {
            if self.pending_in.len() >= CR2_IN_QUEUE {
                return;
            }
        } else if !self.pending_in.is_empty() {
            return;
        }
        self.pending_in.push_back((buf, n));
    }

    /// `[status][payload]` for an ack-enabled packet.
    fn post_status(&mut self, r: &AirResult) {
        let mut answer = [0u8; 1 + MAX_PAYLOAD];
        if !r.acked {
            self.post(&[0x00]);
            return;
        }
        let rpd = r.reply.rssi_dbm > -64;
        answer[0] = 0x01 | (u8::from(rpd) << 1) | (r.retries << 4);
        let p = r.reply.payload();
        let n = p.len();
        if let Some(d) = answer.get_mut(1..1 + n) {
            d.copy_from_slice(p);
        }
        self.post(answer.get(..1 + n).unwrap_or(&[0x00]));
    }

    // ----- PA -----

    fn pa_setup(
        &mut self,
        dir_in: bool,
        req: u8,
        value: u16,
        index: u16,
        out: &[u8],
        inbuf: &mut [u8],
    ) -> Result<usize, UsbError> {
        let wlength = if dir_in { inbuf.len() } else { out.len() };
        let low = value as u8;
        match req {
            request::LAUNCH_BOOTLOADER => {
                self.state.in_bootloader = true;
                Ok(0)
            }
            request::SET_RADIO_CHANNEL => {
                if low <= MAX_CHANNEL {
                    self.state.channel = low;
                }
                Ok(0)
            }
            request::SET_DATA_RATE => {
                if let Some(r) = DataRate::from_u8(low) {
                    self.state.rate = r;
                }
                Ok(0)
            }
            request::SET_RADIO_ADDRESS => {
                if wlength != 5 {
                    return Err(UsbError::Stall);
                }
                if dir_in {
                    // The firmware waits for an OUT data stage that an IN request never has.
                    return Err(UsbError::Timeout);
                }
                if let Ok(a) = <[u8; 5]>::try_from(out) {
                    self.state.address = Address(a);
                }
                Ok(5)
            }
            request::SET_RADIO_POWER => {
                self.state.power = low & 0x03;
                Ok(0)
            }
            request::SET_RADIO_ARD => {
                self.state.ard = low;
                Ok(0)
            }
            request::SET_RADIO_ARC => {
                self.state.arc = low;
                Ok(0)
            }
            request::SET_CONT_CARRIER => {
                self.state.cont_carrier = value != 0;
                if !self.state.cont_carrier {
                    if let Some((buf, n)) = self.held_out.take() {
                        self.pa_packet(buf.get(..n).unwrap_or(&[]));
                    }
                }
                Ok(0)
            }
            request::ACK_ENABLE => {
                self.state.ack_enabled = value != 0;
                Ok(0)
            }
            request::CHANNEL_SCAN if !dir_in => {
                if wlength < 1 {
                    return Err(UsbError::Stall);
                }
                let start = u16::from(low);
                let stop = index.min(u16::from(MAX_CHANNEL));
                let inc = if self.state.rate == DataRate::Rate2M {
                    2
                } else {
                    1
                };
                let mut packet = [0u8; USB_PACKET];
                let n = out.len().min(USB_PACKET);
                if let (Some(d), Some(s)) = (packet.get_mut(..n), out.get(..n)) {
                    d.copy_from_slice(s);
                }
                self.scan_len = 0;
                let mut ch = start;
                while ch <= stop && self.scan_len < MAX_SCAN {
                    self.state.channel = ch as u8;
                    let r = self.air_send(packet.get(..n).unwrap_or(&[]), true);
                    if r.acked {
                        if let Some(slot) = self.scan_result.get_mut(self.scan_len) {
                            *slot = ch as u8;
                        }
                        self.scan_len += 1;
                    }
                    ch += inc;
                }
                Ok(n)
            }
            request::CHANNEL_SCAN => Ok(self.copy_scan(inbuf)),
            request::SET_MODE if !dir_in => {
                self.state.mode = low;
                Ok(0)
            }
            _ => Err(UsbError::Stall),
        }
    }

    fn copy_scan(&self, inbuf: &mut [u8]) -> usize {
        let n = inbuf.len().min(self.scan_len);
        if let (Some(d), Some(s)) = (inbuf.get_mut(..n), self.scan_result.get(..n)) {
            d.copy_from_slice(s);
        }
        n
    }

    /// One USB OUT packet through `legacyRun`.
    fn pa_packet(&mut self, data: &[u8]) {
        self.pay(self.config.timing.bulk);
        if self.state.mode != 0 {
            return;
        }
        let double = self.config.personality.at_least(0x9955);
        let tlen = data
            .len()
            .min(if double { USB_PACKET } else { MAX_PAYLOAD });
        let data = data.get(..tlen).unwrap_or(&[]);
        if self.state.ack_enabled {
            let packet = data.get(..tlen.min(MAX_PAYLOAD)).unwrap_or(&[]);
            let r = self.air_send(packet, true);
            self.post_status(&r);
        } else if tlen <= MAX_PAYLOAD {
            self.air_send(data, false);
        } else {
            let half = tlen / 2;
            let (a, rest) = data.split_at(half);
            self.air_send(a, false);
            self.air_send(rest.get(..half).unwrap_or(&[]), false);
        }
    }

    // ----- Crazyradio 2.0 -----

    fn cr2_setup(
        &mut self,
        dir_in: bool,
        req: u8,
        value: u16,
        index: u16,
        out: &[u8],
        inbuf: &mut [u8],
    ) -> Result<usize, UsbError> {
        let wlength = if dir_in { inbuf.len() } else { out.len() };
        // The inline, sniffer and loss-simulation requests exist from 5.1 on (assumed for the
        // last two; inline mode per Bitcraze's 5.1 release).
        let ext = self.config.personality.at_least(0x0501);
        let done = if dir_in { 0 } else { out.len() };
        match req {
            request::SET_RADIO_CHANNEL
            | request::SET_RADIO_ADDRESS
            | request::SET_DATA_RATE
            | request::SET_RADIO_POWER
            | request::SET_RADIO_ARD
            | request::SET_RADIO_ARC
            | request::ACK_ENABLE
            | request::SET_CONT_CARRIER
            | request::SET_MODE => {
                self.cr2_command(dir_in, req, value, wlength, out);
                Ok(done)
            }
            request::CHANNEL_SCAN if !dir_in => {
                self.cr2_scan(low_byte(value), low_byte(index), out);
                Ok(done)
            }
            request::CHANNEL_SCAN => Ok(self.copy_scan(inbuf)),
            request::LAUNCH_BOOTLOADER => {
                self.state.in_bootloader = true;
                Ok(0)
            }
            request::SET_INLINE_MODE if ext => {
                // legacy_usb.c queues values up to 2 and stalls others; RSSI mode needs 5.3.
                let max = if self.config.personality.at_least(0x0503) {
                    2
                } else {
                    1
                };
                if value > max {
                    return Err(UsbError::Stall);
                }
                if wlength == 0 {
                    self.state.inline = value as u8;
                }
                Ok(done)
            }
            request::SET_RADIO_MODE if ext => {
                if value > 1 {
                    return Err(UsbError::Stall);
                }
                if wlength == 0 {
                    self.sniffer = value == 1;
                    if self.sniffer {
                        self.state.inline = 0;
                    }
                }
                Ok(done)
            }
            // SET_SNIFFER_ADDRESS: accepted; sniffing is not emulated.
            0x25 if ext => Ok(done),
            // GET_SNIFFER_DROP_COUNT: a little-endian u32, always 0 here.
            0x26 if ext && dir_in => {
                let n = inbuf.len().min(4);
                if let Some(d) = inbuf.get_mut(..n) {
                    d.fill(0);
                }
                Ok(n)
            }
            request::SET_PACKET_LOSS_SIMULATION if ext => {
                if let (false, &[loss, ack_loss]) = (dir_in, out) {
                    self.config.packet_loss = f64::from(loss.min(100)) / 100.0;
                    self.config.ack_loss = f64::from(ack_loss.min(100)) / 100.0;
                }
                Ok(done)
            }
            _ => Err(UsbError::Stall),
        }
    }

    /// `handle_vendor_command` of legacy_usb.c: a wrong wLength means "ignored"; channel,
    /// address, valid data rate and ack enable end inline mode.
    fn cr2_command(&mut self, dir_in: bool, req: u8, value: u16, wlength: usize, out: &[u8]) {
        if req == request::SET_RADIO_ADDRESS {
            // An IN request has no data stage: the firmware would use stale bytes; we skip.
            if wlength == 5 && !dir_in {
                if let Ok(a) = <[u8; 5]>::try_from(out) {
                    self.state.address = Address(a);
                    self.state.inline = 0;
                }
            }
            return;
        }
        if wlength != 0 {
            return;
        }
        match req {
            request::SET_RADIO_CHANNEL => {
                if value <= 100 {
                    self.state.channel = value as u8;
                }
                self.state.requested_channel = value as u8;
                self.state.inline = 0;
            }
            request::SET_DATA_RATE if value < 3 => {
                match value {
                    1 => self.state.rate = DataRate::Rate1M,
                    2 => self.state.rate = DataRate::Rate2M,
                    _ => {}
                }
                self.state.requested_rate = value as u8;
                self.state.inline = 0;
            }
            request::SET_RADIO_POWER => self.state.power = value.min(3) as u8,
            request::SET_RADIO_ARD => {}
            request::SET_RADIO_ARC => self.state.arc = (value & 0x0F) as u8,
            request::ACK_ENABLE => {
                self.state.ack_enabled = value != 0;
                self.state.inline = 0;
            }
            request::SET_CONT_CARRIER => self.state.cont_carrier = value != 0,
            _ => {}
        }
    }

    /// `fw_scan` of legacy_usb.c: every channel from start to stop, no 2M stride, no cap at
    /// 100, packet capped at 32 bytes, at most 32 results; `state.channel` is not updated,
    /// the radio is.
    fn cr2_scan(&mut self, start: u8, stop: u8, out: &[u8]) {
        self.scan_len = 0;
        if stop < start {
            return;
        }
        let n = out.len().min(MAX_PAYLOAD);
        let mut packet = [0u8; MAX_PAYLOAD];
        if let (Some(d), Some(s)) = (packet.get_mut(..n), out.get(..n)) {
            d.copy_from_slice(s);
        }
        for ch in start..=stop {
            self.state.channel = ch;
            let r = self.air_send(packet.get(..n).unwrap_or(&[]), true);
            if r.acked {
                if let Some(slot) = self.scan_result.get_mut(self.scan_len) {
                    *slot = ch;
                }
                self.scan_len += 1;
                if self.scan_len >= MAX_SCAN_CR2 {
                    return;
                }
            }
        }
    }

    /// `state.datarate != 0 && state.channel <= 100`; with the carrier on we assume nothing
    /// goes out either (the source does not say).
    fn cr2_sendable(&self) -> bool {
        self.state.requested_rate != 0
            && self.state.requested_channel <= 100
            && !self.state.cont_carrier
    }

    /// One USB OUT packet through `crazyradio_out_cb`: a full 64-byte packet means more
    /// follows, so it is held and the next ones appended (up to 128 bytes) until a short one.
    /// A transfer of exactly 64 bytes therefore waits for the next transfer.
    fn cr2_usb_packet(&mut self, chunk: &[u8]) {
        if let Some((mut buf, len)) = self.accum.take() {
            let room = CR2_OUT_MAX - len;
            let take = chunk.len().min(room);
            if let (Some(d), Some(s)) = (buf.get_mut(len..len + take), chunk.get(..take)) {
                d.copy_from_slice(s);
            }
            if chunk.len() < USB_PACKET {
                self.cr2_command_data(buf.get(..len + take).unwrap_or(&[]));
            } else {
                self.accum = Some((buf, len + take));
            }
            return;
        }
        if chunk.len() == USB_PACKET {
            let mut buf = [0u8; CR2_OUT_MAX];
            if let Some(d) = buf.get_mut(..USB_PACKET) {
                d.copy_from_slice(chunk);
            }
            self.accum = Some((buf, USB_PACKET));
            return;
        }
        self.cr2_command_data(chunk);
    }

    /// One reassembled OUT through the Crazyradio 2.0's `usb_thread`.
    fn cr2_command_data(&mut self, data: &[u8]) {
        self.pay(self.config.timing.bulk);
        if self.sniffer {
            return;
        }
        if self.state.inline != 0 {
            self.cr2_inline(data);
            return;
        }
        let len = data.len();
        let packet = if !self.state.ack_enabled && len > MAX_PAYLOAD {
            // The first half goes out at once, before the settings are looked at.
            let half = len / 2;
            let (a, rest) = data.split_at(half);
            self.air_send(a, false);
            rest.get(..half).unwrap_or(&[])
        } else {
            data.get(..len.min(MAX_PAYLOAD)).unwrap_or(&[])
        };
        if !self.cr2_sendable() {
            self.post(&[0x00]);
            return;
        }
        let ack = self.state.ack_enabled;
        let r = self.air_send(packet, ack);
        if ack {
            self.post_status(&r);
        }
    }

    /// Inline mode: OUT `[len][rate | ack << 4][channel][address 5][payload]`, IN
    /// `[len][flags][rssi in mode 2][ack payload]`, flags bit0 ack, bit1 ack stronger than
    /// -64 dBm, bit2 invalid settings, bits 4-7 retries (legacy_usb.c `inline_mode_out_header`,
    /// `inline_mode_in_header`). The header is taken as is: settings apply even when they are
    /// then found unsendable (rate 0 or 3, channel > 100), which answers "invalid settings".
    fn cr2_inline(&mut self, data: &[u8]) {
        let with_rssi = self.state.inline == 2;
        let head = if with_rssi { 3 } else { 2 };
        let h = InlineHeader::parse(data);
        self.state.channel = h.channel;
        self.state.requested_channel = h.channel;
        self.state.requested_rate = h.rate_bits;
        match h.rate_bits {
            1 => self.state.rate = DataRate::Rate1M,
            2 => self.state.rate = DataRate::Rate2M,
            _ => {}
        }
        self.state.ack_enabled = h.ack;
        self.state.address = h.address;
        let mut answer = [0u8; 3 + MAX_PAYLOAD];
        if !self.cr2_sendable() {
            answer[0] = head as u8;
            answer[1] = 0x04;
            self.post(answer.get(..head).unwrap_or(&[]));
            return;
        }
        let payload = h.payload.get(..h.len).unwrap_or(&[]);
        let r = self.air_send(payload, h.ack);
        let mut flags = u8::from(r.acked);
        let mut n = 0;
        if h.ack && r.acked {
            flags |= (u8::from(r.reply.rssi_dbm > -64) << 1) | (r.retries << 4);
        }
        if r.acked {
            let p = r.reply.payload();
            n = p.len();
            if let Some(d) = answer.get_mut(head..head + n) {
                d.copy_from_slice(p);
            }
        }
        answer[0] = (head + n) as u8;
        answer[1] = flags;
        if with_rssi {
            answer[2] = if r.acked {
                (-r.reply.rssi_dbm).clamp(0, 255) as u8
            } else {
                0
            };
        }
        self.post(answer.get(..head + n).unwrap_or(&[]));
    }

    fn bulk_out_inner(
        &mut self,
        endpoint: u8,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        if self.state.in_bootloader {
            return Err(UsbError::NoDevice);
        }
        if endpoint != EP_OUT {
            return Err(UsbError::Other(format!(
                "no bulk OUT endpoint 0x{endpoint:02x}"
            )));
        }
        // The host controller splits a transfer into 64-byte USB packets; the firmware sees
        // each one. A zero-length transfer is one empty packet.
        let mut chunks = data.chunks(USB_PACKET);
        let first = chunks.next().unwrap_or(&[]);
        for chunk in std::iter::once(first).chain(chunks) {
            if self.cr2() {
                self.cr2_usb_packet(chunk);
                continue;
            }
            if self.state.cont_carrier {
                if self.held_out.is_some() {
                    self.pay(timeout);
                    return Err(UsbError::Timeout);
                }
                let mut buf = [0u8; USB_PACKET];
                if let Some(d) = buf.get_mut(..chunk.len()) {
                    d.copy_from_slice(chunk);
                }
                self.held_out = Some((buf, chunk.len()));
                continue;
            }
            self.pa_packet(chunk);
        }
        Ok(data.len())
    }

    fn bulk_in_inner(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        if self.state.in_bootloader {
            return Err(UsbError::NoDevice);
        }
        if endpoint != EP_IN {
            return Err(UsbError::Other(format!(
                "no bulk IN endpoint 0x{endpoint:02x}"
            )));
        }
        let Some((answer, n)) = self.pending_in.pop_front() else {
            self.pay(timeout);
            return Err(UsbError::Timeout);
        };
        let Some(dst) = buf.get_mut(..n) else {
            // libusb reports an answer larger than the buffer as an overflow.
            return Err(UsbError::Other(
                "overflow: answer larger than buffer".into(),
            ));
        };
        dst.copy_from_slice(answer.get(..n).unwrap_or(&[]));
        Ok(n)
    }
}

fn low_byte(v: u16) -> u8 {
    (v & 0xFF) as u8
}

/// An inline-mode OUT header as the Crazyradio 2.0 reads it: straight from its buffer, which
/// we model as zero beyond the bytes received. The payload length is `len - 8`, clamped to
/// 0..=32 (the firmware clamps to 40 and does not guard against `len < 8`).
struct InlineHeader {
    rate_bits: u8,
    ack: bool,
    channel: u8,
    address: Address,
    payload: [u8; MAX_PAYLOAD],
    len: usize,
}

impl InlineHeader {
    fn parse(data: &[u8]) -> InlineHeader {
        let byte = |i: usize| data.get(i).copied().unwrap_or(0);
        let mut address = [0u8; 5];
        for (i, a) in address.iter_mut().enumerate() {
            *a = byte(3 + i);
        }
        let len = usize::from(byte(0)).saturating_sub(8).min(MAX_PAYLOAD);
        let mut payload = [0u8; MAX_PAYLOAD];
        for (i, p) in payload.iter_mut().enumerate().take(len) {
            *p = byte(8 + i);
        }
        InlineHeader {
            rate_bits: byte(1) & 0x03,
            ack: byte(1) & 0x10 != 0,
            channel: byte(2),
            address: Address(address),
            payload,
            len,
        }
    }
}

/// The PA's ARD register step for a raw ARD byte (crazyradio-firmware: firmware/src/radio.c
/// `radioUpdateRetr`, ack-payload capacity per 250 us step from the nRF24L01 datasheet).
fn pa_ard_step(ard: u8, rate: DataRate) -> u8 {
    if ard & 0x80 == 0 {
        return ard & 0x0F;
    }
    let nbytes = (ard & 0x7F).min(32);
    let table: &[u8] = match rate {
        DataRate::Rate250K => &[0, 0, 8, 16, 24, 32],
        DataRate::Rate1M => &[15, 32],
        DataRate::Rate2M => &[5, 32],
    };
    table
        .iter()
        .position(|&cap| cap >= nbytes)
        .unwrap_or(table.len().saturating_sub(1)) as u8
}

impl UsbBackend for EmulatedDongle {
    fn control_out(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let result = if self.state.in_bootloader {
            Err(UsbError::NoDevice)
        } else {
            self.pay(self.config.timing.control);
            if self.cr2() {
                self.cr2_setup(false, request, value, index, data, &mut [])
            } else {
                self.pa_setup(false, request, value, index, data, &mut [])
            }
        };
        if result == Err(UsbError::Timeout) {
            self.pay(timeout);
        }
        self.settle();
        if !self.config.record_transfers {
            return result;
        }
        self.record(TransferRecord {
            kind: TransferKind::ControlOut,
            request,
            value,
            index,
            endpoint: 0,
            data: data.to_vec(),
            timeout,
            result: result.clone(),
        });
        result
    }

    fn control_in(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let result = if self.state.in_bootloader {
            Err(UsbError::NoDevice)
        } else {
            self.pay(self.config.timing.control);
            if self.cr2() {
                self.cr2_setup(true, request, value, index, &[], buf)
            } else {
                self.pa_setup(true, request, value, index, &[], buf)
            }
        };
        if result == Err(UsbError::Timeout) {
            self.pay(timeout);
        }
        self.settle();
        if !self.config.record_transfers {
            return result;
        }
        let n = *result.as_ref().unwrap_or(&0);
        let data = buf.get(..n).unwrap_or(&[]).to_vec();
        self.record(TransferRecord {
            kind: TransferKind::ControlIn,
            request,
            value,
            index,
            endpoint: 0,
            data,
            timeout,
            result: result.clone(),
        });
        result
    }

    fn bulk_out(
        &mut self,
        endpoint: u8,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let result = self.bulk_out_inner(endpoint, data, timeout);
        self.settle();
        if self.config.record_transfers {
            self.record(TransferRecord {
                kind: TransferKind::BulkOut,
                request: 0,
                value: 0,
                index: 0,
                endpoint,
                data: data.to_vec(),
                timeout,
                result: result.clone(),
            });
        }
        result
    }

    fn bulk_in(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let result = self.bulk_in_inner(endpoint, buf, timeout);
        self.settle();
        if self.config.record_transfers {
            let n = *result.as_ref().unwrap_or(&0);
            self.record(TransferRecord {
                kind: TransferKind::BulkIn,
                request: 0,
                value: 0,
                index: 0,
                endpoint,
                data: buf.get(..n).unwrap_or(&[]).to_vec(),
                timeout,
                result: result.clone(),
            });
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_is_deterministic_and_roughly_uniform() {
        let mut a = SplitMix64(42);
        let mut b = SplitMix64(42);
        let xs: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        let ys: Vec<u64> = (0..8).map(|_| b.next_u64()).collect();
        assert_eq!(xs, ys);
        assert_ne!(xs[0], xs[1]);
        let mut r = SplitMix64(7);
        let hits = (0..100_000).filter(|_| r.chance(0.25)).count();
        assert!((24_000..26_000).contains(&hits), "{hits}");
        assert!(!r.chance(0.0));
        assert!(r.chance(1.0));
        assert!(!r.chance(f64::NAN));
    }

    #[test]
    fn ard_steps_follow_radio_c() {
        // Default 0xA0 (32 bytes): 500 us at 1M/2M, 1500 us at 250K (protocol reference §1.2).
        assert_eq!(pa_ard_step(0xA0, DataRate::Rate2M), 1);
        assert_eq!(pa_ard_step(0xA0, DataRate::Rate1M), 1);
        assert_eq!(pa_ard_step(0xA0, DataRate::Rate250K), 5);
        assert_eq!(pa_ard_step(0x85, DataRate::Rate2M), 0);
        assert_eq!(pa_ard_step(0x80, DataRate::Rate250K), 0);
        assert_eq!(pa_ard_step(0xFF, DataRate::Rate250K), 5);
        assert_eq!(pa_ard_step(0x0F, DataRate::Rate2M), 15);
        assert_eq!(pa_ard_step(0x13, DataRate::Rate2M), 3);
    }

    #[test]
    fn inline_header_parsing() {
        let out = [10, 0x12, 80, 0xE7, 0xE7, 0xE7, 0xE7, 0x01, 0xFF, 0x01];
        let h = InlineHeader::parse(&out);
        assert_eq!((h.rate_bits, h.ack, h.channel), (2, true, 80));
        assert_eq!(h.address, Address([0xE7, 0xE7, 0xE7, 0xE7, 0x01]));
        assert_eq!(&h.payload[..h.len], &[0xFF, 0x01]);
        // A length byte beyond the data reads zeros; below 8 means no payload.
        let h = InlineHeader::parse(&[12, 0x01, 5]);
        assert_eq!((h.len, h.channel, h.address), (4, 5, Address([0; 5])));
        assert_eq!(&h.payload[..4], &[0; 4]);
        assert_eq!(InlineHeader::parse(&[3]).len, 0);
        assert_eq!(InlineHeader::parse(&[]).rate_bits, 0);
        assert_eq!(InlineHeader::parse(&[255; 64]).len, 32);
    }

    #[test]
    fn echo_peer_answers() {
        let mut p = EchoPeer::new();
        let t = Timestamp::ZERO;
        assert_eq!(p.on_packet(t, &[0xFF], false).unwrap().payload(), &[0xF3]);
        assert_eq!(
            p.on_packet(t, &[0xF0, 1, 2], false).unwrap().payload(),
            &[0xF0, 1, 2]
        );
        assert_eq!(
            p.on_packet(t, &[0xFC, 9], false).unwrap().payload(),
            &[0xFC, 9],
            "echo port with link bits set"
        );
        assert_eq!(
            p.on_packet(t, &[0xFF, 0x05, 0x01], false)
                .unwrap()
                .payload(),
            &[0xFF, 0x05, 0x01]
        );
        assert!(p.on_packet(t, &[0xFF], true).is_none());
        p.silent = true;
        assert!(p.on_packet(t, &[0xFF], false).is_none());
        assert_eq!((p.received, p.broadcasts), (5, 1));
        assert_eq!(AckReply::new(&[7; 40]).payload().len(), 32);
    }
}
