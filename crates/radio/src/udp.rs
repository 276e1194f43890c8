//! The UDP link: CRTP to a simulated Crazyflie, one packet per datagram.
//!
//! # Wire format (what is implemented)
//!
//! Each UDP datagram carries exactly one CRTP packet: the header byte followed by 0 to 30
//! data bytes, so 1 to 31 bytes in all. There is no checksum, no length field, no connect or
//! disconnect datagram and no safelink: UDP already checksums and frames, and the header's
//! link bits are sent as the packet has them. This is what cflib 0.1.34 sends and accepts
//! (cflib 0.1.34: `crtp/udpdriver.py`, read from the PyPI wheel and checked by driving its
//! `UdpDriver` against a loopback socket: nothing on connect or close, `FD 00` sent as two
//! bytes, a `0C 68 69` datagram received as header 0x0C with data "hi"):
//!
//! * `connect` opens an IPv4 UDP socket, `connect()`s it to `(host, port)` of
//!   `udp://<host>:<port>` and sends nothing; the first datagram cflib then sends is the
//!   link-source probe `FD 00` (cflib: `crazyflie/platformservice.py`
//!   `_request_protocol_version`);
//! * `send_packet` sends header and data, nothing appended;
//! * every datagram received (up to 1024 bytes) becomes a packet: byte 0 the header, the rest
//!   the data; an empty datagram is skipped;
//! * `close` only closes the socket;
//! * `scan_interface` sends the single byte `FF` (a null packet) to ports 19850..=19859 of
//!   127.0.0.1 (or `$SCAN_ADDRESS`) and reports every port that answers anything within
//!   100 ms.
//!
//! # Older conventions (documented, not implemented)
//!
//! * cflib before its UdpDriver rewrite (bitcraze/crazyflie-lib-python `cflib/crtp/udpdriver.py`
//!   at 9b8c9ed, the 0.1.x era): fixed peer `localhost:7777`, sent `FF 01 01 01` on connect and
//!   `FF 01 02 02` on close, and appended a checksum byte (sum of header and data mod 256) to
//!   every packet it sent; it dropped the last byte of every datagram it received.
//! * CrazySim's cflib fork (llanesc/crazyflie-lib-python `cflib/crtp/udpdriver.py`, branch
//!   sitl-release): no checksum, but sends the single byte `F3` on connect and `F4` on close.
//!   The CrazySim Gazebo plugin of that generation (`crazysim_plugin.cpp`,
//!   `recvCfLibThread`) ignores every client datagram until that 1-byte `F3` arrives and
//!   forgets the client on a 1-byte `F4`, so unmodified cflib 0.1.34 (which sends neither)
//!   cannot connect to it. Later CrazySim releases accept upstream cflib (CrazySim issue #34,
//!   IMRCLab/crazyswarm2 issue #846); CrazySim's CPX bridge registers with a 1-byte `FF` and
//!   skips 1-byte `FF` echoes.
//!
//! A server that must accept unmodified cflib 0.1.34 (Streamline's simulator) therefore learns
//! its client from the source address of the first datagram of any kind, answers a 1-byte `FF`
//! (so cflib's scan finds it), and may treat 1-byte `F3`/`F4` as the fork's connect and
//! disconnect. The `k`-th Crazyflie, counted from 0, listens on port `19850 + k`
//! ([`crate::uri::CRAZYSIM_BASE_PORT`]).
//!
//! [`UdpLink`] is the client side of that convention and sends exactly what cflib 0.1.34
//! sends. Datagrams that are not a valid [`Packet`] (empty, longer than 31 bytes, or a generic
//! setpoint whose length the firmware would reject) are counted in [`UdpStats::malformed`] and
//! dropped.

use std::io;
use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr, ToSocketAddrs, UdpSocket};
use std::time::{Duration, Instant};

use streamline_crtp::Packet;
use thiserror::Error;

use crate::uri::UdpUri;

/// Receive buffer size, bytes: the largest UDP payload, so an oversized datagram is seen whole
/// and rejected on every platform (Windows fails a receive into a smaller buffer).
const RECV_BUF: usize = 65_536;

/// Datagrams read without waiting once the deadline has passed, so a poll with a zero timeout
/// still finds a valid packet queued behind a few malformed ones, yet a flood cannot hold
/// `recv_timeout` forever.
const DRAIN_AFTER_DEADLINE: usize = 16;

/// Errors of the UDP link.
///
/// An OS error is part of the message and deliberately not the [`std::error::Error::source`]:
/// a reporter that prints the chain (anyhow's `{:#}`) would say it twice.
#[derive(Debug, Error)]
pub enum UdpError {
    /// The host name could not be resolved.
    #[error("cannot resolve {uri}: {error}")]
    Resolve {
        /// the URI as displayed
        uri: String,
        /// the resolver's error
        error: io::Error,
    },
    /// The host name resolved to no address.
    #[error("{uri} resolves to no address")]
    NoAddress {
        /// the URI as displayed
        uri: String,
    },
    /// Opening, binding or connecting the socket failed.
    #[error("cannot open a UDP socket to {peer}: {error}")]
    Socket {
        /// the peer address
        peer: SocketAddr,
        /// the OS error
        error: io::Error,
    },
    /// The peer's host reported that nothing listens on its port (ICMP port unreachable,
    /// reported by the OS on a later send or receive). The link stays usable: the simulator
    /// may not have started yet.
    #[error("nothing is listening at udp://{peer} (is the simulator running?)")]
    Refused {
        /// the peer address
        peer: SocketAddr,
    },
    /// Any other send or receive failure.
    #[error("UDP {op} with {peer} failed: {error}")]
    Io {
        /// `send` or `receive`
        op: &'static str,
        /// the peer address
        peer: SocketAddr,
        /// the OS error
        error: io::Error,
    },
}

/// Counters of a [`UdpLink`] since it was opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct UdpStats {
    /// Packets sent, one datagram each.
    pub sent: u64,
    /// Valid packets received.
    pub received: u64,
    /// Datagrams received and dropped because they were not a valid CRTP packet.
    pub malformed: u64,
}

/// A blocking UDP client link to one simulated Crazyflie.
///
/// The socket is connected to the peer, so the OS drops datagrams from any other address.
#[derive(Debug)]
pub struct UdpLink {
    socket: UdpSocket,
    peer: SocketAddr,
    buf: Vec<u8>,
    stats: UdpStats,
}

impl UdpLink {
    /// Resolve `uri` and open a link to it. IPv4 addresses are preferred when a name resolves
    /// to both families, as cflib only speaks IPv4. Nothing is sent.
    pub fn connect(uri: &UdpUri) -> Result<UdpLink, UdpError> {
        let addrs: Vec<SocketAddr> = (uri.host(), uri.port())
            .to_socket_addrs()
            .map_err(|error| UdpError::Resolve {
                uri: uri.to_string(),
                error,
            })?
            .collect();
        let peer = addrs
            .iter()
            .find(|a| a.is_ipv4())
            .or_else(|| addrs.first())
            .copied()
            .ok_or_else(|| UdpError::NoAddress {
                uri: uri.to_string(),
            })?;
        UdpLink::connect_addr(peer)
    }

    /// Open a link to `peer` from an ephemeral local port. Nothing is sent.
    pub fn connect_addr(peer: SocketAddr) -> Result<UdpLink, UdpError> {
        let local: SocketAddr = match peer {
            SocketAddr::V4(_) => (Ipv4Addr::UNSPECIFIED, 0).into(),
            SocketAddr::V6(_) => (Ipv6Addr::UNSPECIFIED, 0).into(),
        };
        let sock_err = |error| UdpError::Socket { peer, error };
        let socket = UdpSocket::bind(local).map_err(sock_err)?;
        socket.connect(peer).map_err(sock_err)?;
        Ok(UdpLink {
            socket,
            peer,
            buf: vec![0; RECV_BUF],
            stats: UdpStats::default(),
        })
    }

    /// Send one packet as one datagram.
    pub fn send(&mut self, packet: &Packet) -> Result<(), UdpError> {
        let (bytes, len) = packet.to_bytes();
        let data = bytes.get(..len).unwrap_or(&bytes);
        loop {
            match self.socket.send(data) {
                Ok(_) => {
                    self.stats.sent += 1;
                    return Ok(());
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(self.io_error("send", e)),
            }
        }
    }

    /// Wait up to `timeout` for a valid packet; `Ok(None)` if none arrived in time.
    ///
    /// Never returns `Ok(None)` before `timeout` has elapsed. Malformed datagrams are counted
    /// and skipped without extending the deadline. `Duration::ZERO` polls: it returns a packet
    /// already queued, or `None` at once.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Packet>, UdpError> {
        let start = Instant::now();
        let deadline = start.checked_add(timeout);
        let mut drained = 0;
        loop {
            let remaining = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => timeout,
            };
            let result = if remaining.is_zero() {
                if drained == DRAIN_AFTER_DEADLINE {
                    return Ok(None);
                }
                drained += 1;
                self.recv_nonblocking()
            } else {
                self.socket
                    .set_read_timeout(Some(remaining))
                    .map_err(|e| self.io_error("receive", e))?;
                self.socket.recv(&mut self.buf)
            };
            match result {
                Ok(n) => {
                    let datagram = self.buf.get(..n).unwrap_or(&[]);
                    match Packet::try_from(datagram) {
                        Ok(p) => {
                            self.stats.received += 1;
                            return Ok(Some(p));
                        }
                        Err(_) => self.stats.malformed += 1,
                    }
                }
                Err(e) if is_timeout(&e) => {
                    if remaining.is_zero() {
                        return Ok(None);
                    }
                    // Timed out (possibly a little early on some platforms): re-check the
                    // deadline at the top of the loop.
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io_error("receive", e)),
            }
        }
    }

    fn recv_nonblocking(&mut self) -> io::Result<usize> {
        self.socket.set_nonblocking(true)?;
        let r = self.socket.recv(&mut self.buf);
        let restore = self.socket.set_nonblocking(false);
        let n = r?;
        restore.map(|_| n)
    }

    fn io_error(&self, op: &'static str, e: io::Error) -> UdpError {
        if e.kind() == io::ErrorKind::ConnectionRefused {
            UdpError::Refused { peer: self.peer }
        } else {
            UdpError::Io {
                op,
                peer: self.peer,
                error: e,
            }
        }
    }

    /// The local address the link sends from.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// The simulated Crazyflie's address.
    pub fn peer_addr(&self) -> SocketAddr {
        self.peer
    }

    /// Counters since the link was opened.
    pub fn stats(&self) -> UdpStats {
        self.stats
    }
}

/// Timeouts are `WouldBlock` on Unix and `TimedOut` on Windows.
fn is_timeout(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use streamline_crtp::packet::port;

    #[test]
    fn an_os_error_is_said_once_by_a_reporter_that_prints_the_chain() {
        let e = UdpError::Io {
            op: "send",
            peer: (Ipv4Addr::LOCALHOST, 19850).into(),
            error: io::Error::other("no buffer space"),
        };
        assert!(std::error::Error::source(&e).is_none());
        assert_eq!(
            e.to_string(),
            "UDP send with 127.0.0.1:19850 failed: no buffer space"
        );
    }

    /// The Crazyflie side: a plain socket on an ephemeral loopback port.
    fn crazyflie() -> (UdpSocket, UdpUri) {
        let sock = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let addr = sock.local_addr().unwrap();
        let uri = UdpUri::from_ip(addr.ip(), addr.port()).unwrap();
        (sock, uri)
    }

    const WAIT: Duration = Duration::from_secs(5);

    #[test]
    fn packets_round_trip_both_ways_byte_exact() {
        let (cf, uri) = crazyflie();
        let mut link = UdpLink::connect(&uri).unwrap();
        assert_eq!(link.peer_addr(), cf.local_addr().unwrap());

        // Uplink: exactly header + data, no checksum or framing (cflib 0.1.34).
        let probe = Packet::new(port::LINK, 1, &[0]).unwrap();
        link.send(&probe).unwrap();
        let mut buf = [0u8; 64];
        let (n, client) = cf.recv_from(&mut buf).unwrap();
        assert_eq!(&buf[..n], &[0xFD, 0x00]);
        assert_eq!(client.port(), link.local_addr().unwrap().port());

        link.send(&Packet::NULL).unwrap();
        let (n, _) = cf.recv_from(&mut buf).unwrap();
        assert_eq!(&buf[..n], &[0xFF]);

        // Downlink: a full 31-byte packet and a header-only one.
        let data: Vec<u8> = (0..30).collect();
        let mut full = vec![0x0C];
        full.extend_from_slice(&data);
        cf.send_to(&full, client).unwrap();
        cf.send_to(&[0xF3], client).unwrap();
        let got = link.recv_timeout(WAIT).unwrap().unwrap();
        assert_eq!((got.port(), got.channel(), got.data()), (0, 0, &data[..]));
        assert_eq!(got.to_vec(), full);
        let got = link.recv_timeout(WAIT).unwrap().unwrap();
        assert!(got.is_null());
        assert_eq!(got.to_vec(), vec![0xF3]);

        assert_eq!(
            link.stats(),
            UdpStats {
                sent: 2,
                received: 2,
                malformed: 0
            }
        );
    }

    #[test]
    fn garbage_and_oversized_datagrams_are_counted_and_dropped() {
        let (cf, uri) = crazyflie();
        let mut link = UdpLink::connect(&uri).unwrap();
        link.send(&Packet::NULL).unwrap();
        let mut buf = [0u8; 8];
        let (_, client) = cf.recv_from(&mut buf).unwrap();

        cf.send_to(&[], client).unwrap(); // no header
        cf.send_to(&[0x55; 32], client).unwrap(); // one byte too long
        cf.send_to(&[0xAB; 2000], client).unwrap(); // far too long
        cf.send_to(&[0x7C, 0x01, 0x02], client).unwrap(); // generic setpoint, wrong length
        cf.send_to(&[0x0C, 0x68, 0x69], client).unwrap(); // console "hi": valid

        let got = link.recv_timeout(WAIT).unwrap().unwrap();
        assert_eq!(got.data(), b"hi");
        assert_eq!(link.stats().malformed, 4);
        assert_eq!(link.stats().received, 1);
    }

    #[test]
    fn timeout_returns_none_and_not_early() {
        let (_cf, uri) = crazyflie();
        let mut link = UdpLink::connect(&uri).unwrap();
        let timeout = Duration::from_millis(30);
        let start = Instant::now();
        assert!(link.recv_timeout(timeout).unwrap().is_none());
        assert!(start.elapsed() >= timeout);
        // A zero timeout polls.
        assert!(link.recv_timeout(Duration::ZERO).unwrap().is_none());
        assert_eq!(link.stats(), UdpStats::default());
    }

    #[test]
    fn unbounded_timeout_does_not_overflow() {
        let (cf, uri) = crazyflie();
        let mut link = UdpLink::connect(&uri).unwrap();
        link.send(&Packet::NULL).unwrap();
        let mut buf = [0u8; 8];
        let (_, client) = cf.recv_from(&mut buf).unwrap();
        cf.send_to(&[0xF3], client).unwrap();
        assert!(link.recv_timeout(Duration::MAX).unwrap().unwrap().is_null());
    }

    #[test]
    fn zero_timeout_poll_finds_a_queued_packet_behind_garbage() {
        let (cf, uri) = crazyflie();
        let mut link = UdpLink::connect(&uri).unwrap();
        link.send(&Packet::NULL).unwrap();
        let mut buf = [0u8; 8];
        let (_, client) = cf.recv_from(&mut buf).unwrap();
        cf.send_to(&[], client).unwrap();
        cf.send_to(&[0x0C, 0x21], client).unwrap();
        // Wait until both are queued, via a blocking receive that sees the first one.
        let first = link.recv_timeout(WAIT).unwrap().unwrap();
        assert_eq!(first.data(), b"!");
        cf.send_to(&[], client).unwrap();
        cf.send_to(&[0x0C, 0x3F], client).unwrap();
        // Give loopback delivery a moment, then poll: the valid packet sits behind garbage.
        std::thread::sleep(Duration::from_millis(50));
        let polled = link.recv_timeout(Duration::ZERO).unwrap().unwrap();
        assert_eq!(polled.data(), b"?");
        assert_eq!(link.stats().malformed, 2);
    }

    #[test]
    fn datagrams_from_other_senders_are_not_delivered() {
        let (cf, uri) = crazyflie();
        let mut link = UdpLink::connect(&uri).unwrap();
        link.send(&Packet::NULL).unwrap();
        let mut buf = [0u8; 8];
        let (_, client) = cf.recv_from(&mut buf).unwrap();
        let stranger = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
        stranger.send_to(&[0x0C, 0x78], client).unwrap();
        cf.send_to(&[0x0C, 0x79], client).unwrap();
        let got = link.recv_timeout(WAIT).unwrap().unwrap();
        assert_eq!(got.data(), b"y");
        assert!(
            link.recv_timeout(Duration::from_millis(20))
                .unwrap()
                .is_none()
        );
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(32))]
        #[test]
        fn any_datagram_is_delivered_iff_it_is_a_valid_packet(
            bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..40)
        ) {
            let (cf, uri) = crazyflie();
            let mut link = UdpLink::connect(&uri).unwrap();
            link.send(&Packet::NULL).unwrap();
            let mut buf = [0u8; 8];
            let (_, client) = cf.recv_from(&mut buf).unwrap();
            cf.send_to(&bytes, client).unwrap();
            cf.send_to(&[0xF7], client).unwrap(); // a valid marker after it
            let first = link.recv_timeout(WAIT).unwrap().unwrap();
            match Packet::try_from(&bytes[..]) {
                Ok(p) => {
                    proptest::prop_assert_eq!(first, p);
                    proptest::prop_assert_eq!(link.stats().malformed, 0);
                }
                Err(_) => {
                    proptest::prop_assert_eq!(first.to_vec(), vec![0xF7]);
                    proptest::prop_assert_eq!(link.stats().malformed, 1);
                }
            }
        }
    }

    #[test]
    fn connect_resolves_names_and_prefers_ipv4() {
        let (cf, addr_uri) = crazyflie();
        let uri = UdpUri::new("localhost", addr_uri.port()).unwrap();
        let mut link = UdpLink::connect(&uri).unwrap();
        assert!(link.peer_addr().is_ipv4());
        link.send(&Packet::NULL).unwrap();
        let mut buf = [0u8; 8];
        assert_eq!(cf.recv_from(&mut buf).unwrap().0, 1);
    }

    #[test]
    fn nothing_listening_is_an_error_not_a_panic() {
        // Bind then drop to get a port that is (almost certainly) closed.
        let port = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0))
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let uri = UdpUri::from_ip(Ipv4Addr::LOCALHOST.into(), port).unwrap();
        let mut link = UdpLink::connect(&uri).unwrap();
        link.send(&Packet::NULL).unwrap();
        // Linux reports the ICMP error on the next call; other systems may just time out.
        let r = link.recv_timeout(Duration::from_millis(200));
        if cfg!(target_os = "linux") {
            assert!(matches!(r, Err(UdpError::Refused { .. })), "{r:?}");
            assert!(
                r.unwrap_err()
                    .to_string()
                    .contains("is the simulator running?")
            );
        } else {
            assert!(
                matches!(r, Ok(None) | Err(UdpError::Refused { .. })),
                "{r:?}"
            );
        }
        // The link stays usable once a simulator appears.
        assert!(link.recv_timeout(Duration::ZERO).unwrap().is_none());
    }
}
