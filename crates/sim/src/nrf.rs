//! The Crazyflie's radio chip (nRF51) as the host sees it: ack payloads, null packets,
//! safelink, and the downlink queue.
//!
//! Rules (crazyflie2-nrf-firmware: src/esb.c receive handler and `setupTx`; protocol reference
//! §2.2-§2.3; the same model drives the host link's tests in `streamline-crtp`'s `link.rs`):
//!
//! * `FF 05 xx` (3 bytes) switches safelink on (`xx != 0`) or off. The reply is the same three
//!   bytes, as a service packet; both sequence counters are reset to 1.
//! * Any other packet: without safelink it is always forwarded to the flight controller and
//!   always advances the downlink queue. With safelink it is forwarded only if its up bit
//!   (header bit 3) differs from the chip's `curr_up`, and advances the queue only if its down
//!   bit (bit 2) differs from `curr_down`; otherwise the previous ack payload is repeated.
//! * Advancing drops the packet sent last (unless that was an empty ack) and puts the next one
//!   in the ack; with safelink its header carries `curr_down` in bit 2. With nothing queued the
//!   ack is the one-byte marker `F3 | curr_down << 2`.
//! * Quirk kept on purpose: right after a service reply, the next advance also drops the head
//!   of the queue, which was never sent (the firmware pops unconditionally).
//! * Null packets (`h & 0xF3 == 0xF3`) are link-internal: the flight controller never sees them.
//!
//! Broadcasts (address `FFE7E7E7E7`) never get an ack and are forwarded as they come.

use std::collections::VecDeque;

use streamline_crtp::Packet;

/// Downlink packets the chip and the flight controller's CRTP queue hold together; further
/// packets are refused (the firmware's non-blocking `crtpSendPacket` fails when full).
pub const DOWNLINK_QUEUE: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LastSent {
    EmptyAck,
    Service,
    Queue,
}

/// What the chip made of one received radio packet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NrfRx {
    /// The packet for the flight controller, if it is new and not link-internal.
    pub forward: Option<Packet>,
    /// A new packet that no valid CRTP packet can hold (a generic setpoint of the wrong
    /// length, on which the firmware asserts and reboots).
    pub malformed: bool,
    /// The ack payload (1..=32 bytes).
    pub ack: AckBytes,
}

/// An ack payload, inline (at most 32 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AckBytes {
    buf: [u8; 32],
    len: u8,
}

impl AckBytes {
    fn new(bytes: &[u8]) -> AckBytes {
        let mut buf = [0u8; 32];
        let n = bytes.len().min(32);
        if let (Some(d), Some(s)) = (buf.get_mut(..n), bytes.get(..n)) {
            d.copy_from_slice(s);
        }
        AckBytes { buf, len: n as u8 }
    }

    /// The payload bytes.
    pub fn as_slice(&self) -> &[u8] {
        self.buf.get(..usize::from(self.len)).unwrap_or(&[])
    }
}

/// The nRF side of the radio link of one Crazyflie.
#[derive(Debug, Clone)]
pub struct NrfLink {
    safelink: bool,
    curr_up: u8,
    curr_down: u8,
    txq: VecDeque<Packet>,
    last: LastSent,
    service: Option<AckBytes>,
    empty_ack: u8,
    dropped: u64,
}

impl Default for NrfLink {
    fn default() -> Self {
        NrfLink::new()
    }
}

impl NrfLink {
    /// The chip after power-up: safelink off, nothing queued.
    pub fn new() -> NrfLink {
        NrfLink {
            safelink: false,
            curr_up: 1,
            curr_down: 1,
            txq: VecDeque::with_capacity(DOWNLINK_QUEUE),
            last: LastSent::EmptyAck,
            service: None,
            empty_ack: 0xF7,
            dropped: 0,
        }
    }

    /// Safelink is on.
    pub fn safelink(&self) -> bool {
        self.safelink
    }

    /// Downlink packets waiting (the one in the current ack included).
    pub fn queued(&self) -> usize {
        self.txq.len()
    }

    /// Downlink packets refused because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Queue a downlink packet; false (and counted) if the queue is full.
    pub fn push(&mut self, packet: Packet) -> bool {
        if self.txq.len() >= DOWNLINK_QUEUE {
            self.dropped += 1;
            return false;
        }
        self.txq.push_back(packet);
        true
    }

    /// Take the next downlink packet out of the queue at once, for transports without acks
    /// (UDP); not to be mixed with [`NrfLink::receive`] on the same link.
    pub fn take_next(&mut self) -> Option<Packet> {
        self.txq.pop_front()
    }

    /// Room left in the downlink queue.
    pub fn room(&self) -> usize {
        DOWNLINK_QUEUE.saturating_sub(self.txq.len())
    }

    /// One unicast radio packet received (already known to be acked).
    pub fn receive(&mut self, payload: &[u8]) -> NrfRx {
        let Some(&h) = payload.first() else {
            // A zero-length radio packet: nothing to forward; answer as to a repeat.
            return NrfRx {
                forward: None,
                malformed: false,
                ack: self.setup_tx(true),
            };
        };
        if let [hh, 0x05, on] = *payload {
            if hh & 0xF3 == 0xF3 {
                self.safelink = on != 0;
                self.service = Some(AckBytes::new(payload));
                let ack = self.setup_tx(false);
                self.curr_up = 1;
                self.curr_down = 1;
                return NrfRx {
                    forward: None,
                    malformed: false,
                    ack,
                };
            }
        }
        let mut forward = None;
        let mut malformed = false;
        if !self.safelink || (h & 0x08) != self.curr_up << 3 {
            self.curr_up ^= 1;
            if h & 0xF3 != 0xF3 {
                // Link bits are the chip's business; the flight controller sees them cleared.
                let clean = [h & 0xF3];
                let data = payload.get(1..).unwrap_or(&[]);
                match Packet::with_header(streamline_crtp::Header::from_byte(clean[0]), data) {
                    Ok(p) => forward = Some(p),
                    Err(_) => malformed = true,
                }
            }
        }
        let advance = !self.safelink || (h & 0x04) != self.curr_down << 2;
        if advance {
            self.curr_down ^= 1;
        }
        NrfRx {
            forward,
            malformed,
            ack: self.setup_tx(!advance),
        }
    }

    fn setup_tx(&mut self, retry: bool) -> AckBytes {
        if retry {
            return match self.last {
                LastSent::EmptyAck => AckBytes::new(&[self.empty_ack]),
                LastSent::Service => self.service.unwrap_or(AckBytes::new(&[self.empty_ack])),
                LastSent::Queue => match self.txq.front() {
                    Some(p) => self.wire(p),
                    None => AckBytes::new(&[self.empty_ack]),
                },
            };
        }
        if self.last != LastSent::EmptyAck {
            self.txq.pop_front();
        }
        if self.last == LastSent::Service {
            self.service = None;
        }
        if let Some(s) = self.service {
            self.last = LastSent::Service;
            return s;
        }
        if let Some(p) = self.txq.front() {
            let a = self.wire(p);
            self.last = LastSent::Queue;
            return a;
        }
        self.empty_ack = 0xF3 | self.curr_down << 2;
        self.last = LastSent::EmptyAck;
        AckBytes::new(&[self.empty_ack])
    }

    /// A queued packet as it goes on the air: with safelink the header carries `curr_down`.
    fn wire(&self, p: &Packet) -> AckBytes {
        let mut buf = [0u8; 32];
        let h = p.header().byte();
        buf[0] = if self.safelink {
            (h & 0xF3) | self.curr_down << 2
        } else {
            h
        };
        let d = p.data();
        if let Some(dst) = buf.get_mut(1..1 + d.len()) {
            dst.copy_from_slice(d);
        }
        AckBytes::new(buf.get(..1 + d.len()).unwrap_or(&[]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use streamline_core::Timestamp;
    use streamline_crtp::link::{AckInfo, Link, LinkConfig, LinkEvent};

    fn console(s: &[u8]) -> Packet {
        Packet::new(0, 0, s).unwrap()
    }

    #[test]
    fn plain_mode_acks_and_drains() {
        let mut n = NrfLink::new();
        assert_eq!(n.receive(&[0xFF]).ack.as_slice(), &[0xF3]);
        n.push(console(b"a"));
        n.push(console(b"b"));
        // Without safelink every packet advances the queue.
        assert_eq!(n.receive(&[0xFF]).ack.as_slice(), &[0x0C, b'a']);
        assert_eq!(n.receive(&[0xFF]).ack.as_slice(), &[0x0C, b'b']);
        assert_eq!(n.receive(&[0xFF]).ack.as_slice().len(), 1);
        assert_eq!(n.queued(), 0);
        let rx = n.receive(&[0x3C, 1, 2]);
        assert_eq!(rx.forward.unwrap().header().byte(), 0x30);
        assert!(
            n.receive(&[0xF7]).forward.is_none(),
            "null packets stay in the chip"
        );
    }

    #[test]
    fn safelink_handshake_and_duplicates() {
        let mut n = NrfLink::new();
        let rx = n.receive(&[0xFF, 0x05, 0x01]);
        assert_eq!(rx.ack.as_slice(), &[0xFF, 0x05, 0x01]);
        assert!(n.safelink());
        // Host up = 0: new packet.
        assert!(n.receive(&[0x30, 9]).forward.is_some());
        // Same up bit again: a duplicate, not forwarded.
        assert!(n.receive(&[0x30, 9]).forward.is_none());
        // Up bit flipped: forwarded.
        assert!(n.receive(&[0x38, 9]).forward.is_some());
    }

    /// The host link state machine of `streamline-crtp` against this chip: handshake, then
    /// every queued downlink packet arrives exactly once and in order.
    #[test]
    fn host_link_receives_every_packet_once() {
        let mut now = Timestamp::ZERO;
        let mut link = Link::new(LinkConfig::default(), now);
        let mut nrf = NrfLink::new();
        let mut got = Vec::new();
        let mut pushed = 0u8;
        for i in 0..400 {
            // After the handshake: the chip's post-service quirk would eat an earlier one.
            if i >= 10 && i % 3 == 0 && pushed < 60 {
                nrf.push(console(&[pushed]));
                pushed += 1;
            }
            now += std::time::Duration::from_millis(1);
            let Some(p) = link.poll_background(now) else {
                continue;
            };
            let rx = nrf.receive(&p.to_vec());
            if let Some(d) = link.on_ack(now, &AckInfo::new(rx.ack.as_slice())) {
                got.push(d.data()[0]);
            }
        }
        let mut saw_safelink = false;
        while let Some(e) = link.poll_event() {
            saw_safelink |= e == LinkEvent::SafelinkEnabled;
        }
        assert!(saw_safelink);
        assert_eq!(got, (0..pushed).collect::<Vec<_>>());
    }

    #[test]
    fn full_queue_refuses() {
        let mut n = NrfLink::new();
        for _ in 0..DOWNLINK_QUEUE {
            assert!(n.push(console(b"x")));
        }
        assert!(!n.push(console(b"x")));
        assert_eq!(n.dropped(), 1);
        assert_eq!(n.room(), 0);
    }
}
