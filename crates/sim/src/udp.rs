//! Serving a fleet over UDP with the CrazySim convention: the fleet's Crazyflie of index `k`
//! (0-based: `cf1`, the first, is `k = 0`, address `E7E7E7E701`) on port `base_port + k`, one
//! CRTP packet per datagram, so cflib's `udp://127.0.0.1:19850` (CrazySim's first Crazyflie;
//! "increment the port for each additional drone") and Crazyswarm2's cflib backend fly
//! against it unchanged.
//!
//! What the server does with a datagram, per the client side documented in
//! `streamline_radio::udp` (cflib 0.1.34 `crtp/udpdriver.py` sends nothing on connect or
//! close and never a checksum):
//!
//! * the sender of the latest datagram of any kind becomes that Crazyflie's client (cflib
//!   opens a new socket, hence a new source port, per connection);
//! * a 1-byte `FF` (cflib's scan probe, or a null packet) is answered with a 1-byte `FF`,
//!   unless a fault silences the Crazyflie's radio;
//! * a 1-byte `F4` (the CrazySim cflib fork's disconnect) forgets the client; a 1-byte `F3`
//!   (its connect) only registers it;
//! * any other datagram that is a valid CRTP packet goes to the Crazyflie; empty, oversized
//!   (more than 31 bytes) or otherwise invalid datagrams (a generic setpoint of the wrong
//!   length) are counted and dropped — nothing a peer sends can stop the server;
//! * everything the Crazyflie queues (replies, console, log data) is sent to the client as
//!   soon as the server runs, one datagram per packet; without a client it waits in the
//!   Crazyflie's downlink queue.

use std::io;
use std::net::{IpAddr, Ipv4Addr, SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use streamline_core::Clock;
use streamline_crtp::Packet;
use streamline_radio::CRAZYSIM_BASE_PORT;
use thiserror::Error;

use crate::fleet::{Fleet, SharedAgent, lock};

/// Largest datagram read whole; anything longer is still rejected, never truncated into a
/// valid-looking packet.
const RECV_BUF: usize = 2048;
/// Datagrams taken from one socket per round, so one flooding peer cannot starve the rest.
const MAX_PER_ROUND: usize = 64;

/// Errors of the UDP server.
#[derive(Debug, Error)]
pub enum ServeError {
    /// A port could not be bound.
    ///
    /// The OS error is in the message and deliberately not the `source()`: a reporter that
    /// prints the chain (anyhow's `{:#}`) would say it twice.
    #[error("cannot bind UDP {addr}: {error}")]
    Bind {
        /// the address
        addr: SocketAddr,
        /// the OS error
        error: io::Error,
    },
    /// `base_port + k` overflows the port range.
    #[error("{count} Crazyflies from port {base_port} do not fit below 65536")]
    PortRange {
        /// first port
        base_port: u16,
        /// number of Crazyflies
        count: usize,
    },
}

/// Where to serve.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UdpServerConfig {
    /// Address to bind (default 127.0.0.1: only this machine can fly the fleet).
    pub bind: IpAddr,
    /// Port of the first Crazyflie (index 0, `cf1`; default 19850); the one of index `k` is on
    /// `base_port + k`. 0 lets the OS pick a free port per Crazyflie.
    pub base_port: u16,
    /// Sleep between rounds when nothing arrived (default 1 ms).
    pub idle_sleep: Duration,
}

impl Default for UdpServerConfig {
    fn default() -> Self {
        UdpServerConfig {
            bind: IpAddr::V4(Ipv4Addr::LOCALHOST),
            base_port: CRAZYSIM_BASE_PORT,
            idle_sleep: Duration::from_millis(1),
        }
    }
}

/// Counters of the server.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServeStats {
    /// Datagrams received.
    pub received: u64,
    /// Datagrams dropped as not a valid CRTP packet.
    pub malformed: u64,
    /// Datagrams sent.
    pub sent: u64,
    /// Send failures.
    pub send_errors: u64,
}

struct Slot {
    socket: UdpSocket,
    agent: SharedAgent,
    client: Option<SocketAddr>,
}

/// A fleet served over UDP.
pub struct UdpServer {
    slots: Vec<Slot>,
    clock: Arc<dyn Clock>,
    fleet: Fleet,
    buf: Vec<u8>,
    stats: ServeStats,
    idle_sleep: Duration,
}

impl std::fmt::Debug for UdpServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UdpServer")
            .field("ports", &self.local_addrs())
            .field("stats", &self.stats)
            .finish()
    }
}

impl UdpServer {
    /// Bind one socket per Crazyflie of `fleet`; time comes from `clock`.
    pub fn bind(
        config: &UdpServerConfig,
        fleet: Fleet,
        clock: Arc<dyn Clock>,
    ) -> Result<UdpServer, ServeError> {
        let mut slots = Vec::with_capacity(fleet.len());
        for (k, agent) in fleet.agents().iter().enumerate() {
            let port = if config.base_port == 0 {
                0
            } else {
                u16::try_from(usize::from(config.base_port) + k).map_err(|_| {
                    ServeError::PortRange {
                        base_port: config.base_port,
                        count: fleet.len(),
                    }
                })?
            };
            let addr = SocketAddr::new(config.bind, port);
            let socket = UdpSocket::bind(addr).map_err(|error| ServeError::Bind { addr, error })?;
            socket
                .set_nonblocking(true)
                .map_err(|error| ServeError::Bind { addr, error })?;
            slots.push(Slot {
                socket,
                agent: agent.clone(),
                client: None,
            });
        }
        Ok(UdpServer {
            slots,
            clock,
            fleet,
            buf: vec![0; RECV_BUF],
            stats: ServeStats::default(),
            idle_sleep: config.idle_sleep,
        })
    }

    /// The bound address of each Crazyflie, in fleet order.
    pub fn local_addrs(&self) -> Vec<SocketAddr> {
        self.slots
            .iter()
            .filter_map(|s| s.socket.local_addr().ok())
            .collect()
    }

    /// The fleet being served.
    pub fn fleet(&self) -> &Fleet {
        &self.fleet
    }

    /// Counters so far.
    pub fn stats(&self) -> ServeStats {
        self.stats
    }

    /// One round: take what arrived, advance the fleet to now, send what the Crazyflies
    /// queued. Returns the number of datagrams received.
    pub fn poll_once(&mut self) -> usize {
        let mut got = 0;
        for i in 0..self.slots.len() {
            for _ in 0..MAX_PER_ROUND {
                let Some(slot) = self.slots.get(i) else { break };
                let (n, from) = match slot.socket.recv_from(&mut self.buf) {
                    Ok(x) => x,
                    // WouldBlock ends the round; other errors (an ICMP report from a client
                    // that went away) are not this server's problem.
                    Err(_) => break,
                };
                got += 1;
                self.stats.received += 1;
                let now = self.clock.now();
                let datagram = self.buf.get(..n).unwrap_or(&[]);
                let Some(slot) = self.slots.get_mut(i) else {
                    break;
                };
                match datagram {
                    [0xF4] => {
                        slot.client = None;
                        continue;
                    }
                    [0xF3] => {
                        slot.client = Some(from);
                        continue;
                    }
                    [0xFF] => {
                        slot.client = Some(from);
                        // A silenced Crazyflie answers nothing, polls included, as on the air.
                        if lock(&slot.agent).receive_crtp(now, &Packet::NULL)
                            && slot.socket.send_to(&[0xFF], from).is_ok()
                        {
                            self.stats.sent += 1;
                        }
                        continue;
                    }
                    _ => {}
                }
                slot.client = Some(from);
                match Packet::try_from(datagram) {
                    Ok(p) => {
                        lock(&slot.agent).receive_crtp(now, &p);
                    }
                    Err(_) => self.stats.malformed += 1,
                }
            }
        }
        let now = self.clock.now();
        for slot in &mut self.slots {
            let mut a = lock(&slot.agent);
            a.advance_to(now);
            let Some(client) = slot.client else { continue };
            while let Some(p) = a.pop_downlink() {
                if a.downlink_dropped() {
                    continue;
                }
                match slot.socket.send_to(&p.to_vec(), client) {
                    Ok(_) => self.stats.sent += 1,
                    Err(_) => self.stats.send_errors += 1,
                }
            }
        }
        got
    }

    /// Serve until `stop` is set (checked every round).
    pub fn run(&mut self, stop: &AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            if self.poll_once() == 0 {
                std::thread::sleep(self.idle_sleep);
            }
        }
    }
}

/// Serve `fleet` over UDP on `clock` until `stop` is set: [`UdpServer::bind`] then
/// [`UdpServer::run`]. Returns the counters.
pub fn serve(
    config: &UdpServerConfig,
    fleet: Fleet,
    clock: Arc<dyn Clock>,
    stop: &AtomicBool,
) -> Result<ServeStats, ServeError> {
    let mut server = UdpServer::bind(config, fleet, clock)?;
    server.run(stop);
    Ok(server.stats())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fleet::FleetConfig;
    use streamline_core::{Timestamp, VirtualClock};
    use streamline_crtp::Command;
    use streamline_crtp::link_service::{SourceReply, SourceRequest};

    fn server(n: usize) -> (UdpServer, Arc<VirtualClock>) {
        let clock = Arc::new(VirtualClock::new());
        let fleet = Fleet::new(
            FleetConfig {
                count: n,
                ..FleetConfig::default()
            },
            Timestamp::ZERO,
        );
        let cfg = UdpServerConfig {
            base_port: 0,
            ..UdpServerConfig::default()
        };
        (UdpServer::bind(&cfg, fleet, clock.clone()).unwrap(), clock)
    }

    fn recv_all(s: &UdpSocket) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut buf = [0u8; 64];
        while let Ok(n) = s.recv(&mut buf) {
            out.push(buf[..n].to_vec());
        }
        out
    }

    #[test]
    fn answers_probe_source_and_survives_garbage() {
        let (mut srv, clock) = server(2);
        let addrs = srv.local_addrs();
        assert_eq!(addrs.len(), 2);
        let c = UdpSocket::bind("127.0.0.1:0").unwrap();
        c.connect(addrs[1]).unwrap();
        c.set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        // Garbage of every kind first.
        c.send(&[]).unwrap();
        c.send(&[0xAB; 1500]).unwrap();
        c.send(&[0x7C, 8, 0, 0]).unwrap(); // generic setpoint, wrong length
        let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
        stranger.send_to(&[0x13, 0x37], addrs[1]).unwrap();
        // Then the scan probe and cflib's first packet.
        c.send(&[0xFF]).unwrap();
        c.send(&SourceRequest.encode().to_vec()).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        clock.advance(Duration::from_millis(5));
        srv.poll_once();
        std::thread::sleep(Duration::from_millis(50));
        let got = recv_all(&c);
        assert!(got.contains(&vec![0xFF]), "{got:02x?}");
        let src = got
            .iter()
            .filter_map(|d| Packet::try_from(&d[..]).ok())
            .find_map(|p| SourceReply::decode(&p).ok())
            .expect("source reply");
        assert!(src.is_crazyflie());
        assert!(srv.stats().malformed >= 2, "{:?}", srv.stats());
        // Boot console text reached the client too.
        assert!(got.iter().any(|d| d.first() == Some(&0x0C)), "console");

        // Radio silence: nothing is taken in, nothing goes out.
        assert!(
            srv.fleet()
                .inject(1, crate::FaultAction::Inject(crate::Fault::RadioSilence))
        );
        c.send(&SourceRequest.encode().to_vec()).unwrap();
        c.send(&[0xFF]).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        clock.advance(Duration::from_millis(5));
        srv.poll_once();
        std::thread::sleep(Duration::from_millis(50));
        let got = recv_all(&c);
        assert!(got.is_empty(), "silent, polls included: {got:02x?}");
        let silent = lock(&srv.fleet().agents()[1]).stats().dropped_by_fault;
        assert_eq!(silent, 2);
    }

    #[test]
    fn cf1_is_on_the_base_port_and_a_busy_port_is_named_once() {
        // Three free consecutive ports are not guaranteed; take the OS's pick for cf1's and
        // check the rest of the fleet follows it, or the busy port is reported plainly.
        let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
        let base = probe.local_addr().unwrap().port();
        let clock = Arc::new(VirtualClock::new());
        let fleet = |n| {
            Fleet::new(
                FleetConfig {
                    count: n,
                    ..FleetConfig::default()
                },
                Timestamp::ZERO,
            )
        };
        let cfg = UdpServerConfig {
            base_port: base,
            ..UdpServerConfig::default()
        };
        let err = UdpServer::bind(&cfg, fleet(1), clock.clone()).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.starts_with(&format!("cannot bind UDP 127.0.0.1:{base}: ")),
            "{msg}"
        );
        assert!(
            std::error::Error::source(&err).is_none(),
            "said once: {msg}"
        );
        drop(probe);
        if let Ok(srv) = UdpServer::bind(&cfg, fleet(2), clock) {
            let ports: Vec<u16> = srv.local_addrs().iter().map(|a| a.port()).collect();
            assert_eq!(ports, [base, base + 1], "cf1 on the base port, cf2 next");
            assert_eq!(
                lock(&srv.fleet().agents()[0]).packed_id(),
                1,
                "cf1 is E7E7E7E701"
            );
        }
    }
}
