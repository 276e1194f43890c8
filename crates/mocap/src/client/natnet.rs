//! NatNet client: command-channel handshake, model definitions, frames over multicast or
//! unicast (with keep-alive).
//!
//! Session (NatNet SDK 4.1 PacketClient; libmotioncapture src/optitrack.cpp):
//! 1. From an ephemeral UDP port, send NAT_CONNECT to the server's command port (re-sent every
//!    [`NatNetConfig::handshake_retry`] until NAT_SERVERINFO arrives). SERVERINFO gives the
//!    bitstream version (frame layout), the clock frequency, the data port and whether the
//!    server multicasts, and on which group.
//! 2. Send NAT_REQUEST_MODELDEF; MODELDEF maps streaming ids to rigid-body names. It is
//!    requested again when a frame says the tracked models changed or carries an unknown id
//!    (at most once a second).
//! 3. Multicast: bind the data port and join the group on the `local` interface. Unicast:
//!    Motive sends frames to the client; they are accepted on the command socket and, if it
//!    could be bound, on the data port too, and NAT_KEEPALIVE is sent every
//!    [`NatNetConfig::keepalive`] so Motive keeps streaming.
//! 4. With no frame for [`NatNetConfig::data_timeout`], start again from 1.
//!
//! Never sends NAT_DISCOVERY (broadcast).

use std::collections::BTreeMap;
use std::net::{Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use streamline_core::pose::PoseTable;
use streamline_core::{Clock, FrameTransform};
use tokio::net::UdpSocket;
use tokio::time::Instant;

use super::{Backoff, SourceHandle};
use crate::natnet::{self, Connect, Message, ServerInfo, Version};

/// How to reach a NatNet server.
#[derive(Debug, Clone, PartialEq)]
pub struct NatNetConfig {
    /// `host:port` of the server's command channel (port 1510 by default)
    pub server: String,
    /// local IPv4 address to bind and to join multicast on (default: any)
    pub local: Option<Ipv4Addr>,
    /// multicast group to use regardless of what SERVERINFO says
    pub multicast: Option<Ipv4Addr>,
    /// data port to use instead of SERVERINFO's
    pub data_port: Option<u16>,
    /// frame conversion (Motive streams y up unless set to z up)
    pub transform: FrameTransform,
    /// keep-alive period in unicast
    pub keepalive: Duration,
    /// NAT_CONNECT re-send period until SERVERINFO arrives
    pub handshake_retry: Duration,
    /// re-handshake after this long without a frame
    pub data_timeout: Duration,
    /// wait between failed sessions (socket errors, unsupported version)
    pub backoff: Backoff,
}

impl NatNetConfig {
    /// Defaults for `server`: follow SERVERINFO, z up, 1 s keep-alive, 1 s handshake retry,
    /// 3 s data time-out.
    pub fn new(server: impl Into<String>) -> NatNetConfig {
        NatNetConfig {
            server: server.into(),
            local: None,
            multicast: None,
            data_port: None,
            transform: FrameTransform::Identity,
            keepalive: Duration::from_secs(1),
            handshake_retry: Duration::from_secs(1),
            data_timeout: Duration::from_secs(3),
            backoff: Backoff::default(),
        }
    }
}

/// Start the client on the current tokio runtime.
pub fn spawn(config: NatNetConfig, clock: Arc<dyn Clock>) -> SourceHandle {
    let table = PoseTable::new();
    let task = tokio::spawn(run(config, table.clone(), clock));
    SourceHandle::new(table, Some(task))
}

/// The NAT_CONNECT this client sends: the NatNet 4.1 form, asking for the server's newest
/// bitstream.
pub fn connect_message() -> Vec<u8> {
    natnet::encode_connect(&Connect {
        app_name: "streamline".into(),
        app_version: Version::new(0, 1, 0, 0),
        natnet_version: Version::V4_1,
        options: Some((false, Version::default())),
    })
}

/// The client loop; runs until the task is aborted.
pub async fn run(config: NatNetConfig, table: PoseTable, clock: Arc<dyn Clock>) {
    let mut backoff = config.backoff;
    loop {
        match session(&config, &table, &clock, &mut backoff).await {
            Ok(()) => {}
            Err(e) => {
                let delay = backoff.next_delay();
                tracing::warn!(server = %config.server, error = %e, "natnet session ended");
                table.set_status(format!(
                    "{}: {e}; retrying in {} ms",
                    config.server,
                    delay.as_millis()
                ));
                tokio::time::sleep(delay).await;
            }
        }
    }
}

async fn resolve(server: &str) -> std::io::Result<SocketAddr> {
    tokio::net::lookup_host(server)
        .await?
        .find(SocketAddr::is_ipv4)
        .ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("no IPv4 address for {server}"),
            )
        })
}

async fn handshake(
    config: &NatNetConfig,
    table: &PoseTable,
    cmd: &UdpSocket,
    server: SocketAddr,
) -> std::io::Result<ServerInfo> {
    let hello = connect_message();
    let mut buf = vec![0u8; 65536];
    loop {
        cmd.send_to(&hello, server).await?;
        table.set_status(format!("waiting for SERVERINFO from {server}"));
        let deadline = Instant::now() + config.handshake_retry;
        while let Ok(r) = tokio::time::timeout_at(deadline, cmd.recv_from(&mut buf)).await {
            let (n, from) = r?;
            if from != server {
                continue;
            }
            if let Ok(Message::ServerInfo(info)) =
                natnet::decode(buf.get(..n).unwrap_or(&[]), Version::V3_0)
            {
                return Ok(info);
            }
        }
    }
}

struct State<'a> {
    config: &'a NatNetConfig,
    table: &'a PoseTable,
    clock: &'a Arc<dyn Clock>,
    version: Version,
    clock_hz: Option<u64>,
    names: BTreeMap<i32, String>,
    last_modeldef_request: Option<Instant>,
    last_frame: Instant,
    frames: u64,
    errors: u64,
    last_error: Option<String>,
}

impl State<'_> {
    /// Handle one datagram; returns whether MODELDEF should be requested again.
    fn datagram(&mut self, bytes: &[u8]) -> bool {
        let received = self.clock.now();
        // Judge by the id alone, so a frame with a bad byte count is counted as a bad frame.
        match bytes.get(..2) {
            Some([7, 0]) => match natnet::decode_frame(bytes, self.version) {
                Ok(frame) => {
                    self.last_frame = Instant::now();
                    self.frames += 1;
                    let unknown = frame
                        .rigid_bodies
                        .iter()
                        .any(|rb| !self.names.contains_key(&rb.id));
                    let changed = frame.params & 0x02 != 0;
                    self.table.publish(frame.to_pose_frame(
                        &self.names,
                        self.config.transform,
                        self.clock_hz,
                        received,
                    ));
                    if self.frames == 1 {
                        let bad = match &self.last_error {
                            Some(e) => format!("; {} bad frames so far, last: {e}", self.errors),
                            None => String::new(),
                        };
                        self.table.set_status(format!(
                            "streaming from {} (NatNet {}){bad}",
                            self.config.server, self.version
                        ));
                    }
                    unknown || changed
                }
                Err(e) => {
                    self.errors += 1;
                    tracing::debug!(error = %e, "bad NatNet frame");
                    self.table.set_status(format!(
                        "streaming from {}, {} bad frames, last: {e}",
                        self.config.server, self.errors
                    ));
                    self.last_error = Some(e.to_string());
                    false
                }
            },
            _ => {
                if let Ok(Message::ModelDef(m)) = natnet::decode(bytes, self.version) {
                    self.names = m.rigid_body_names();
                }
                false
            }
        }
    }

    fn modeldef_due(&self) -> bool {
        self.last_modeldef_request
            .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
    }
}

async fn recv_opt(
    sock: Option<&UdpSocket>,
    buf: &mut [u8],
) -> std::io::Result<(usize, SocketAddr)> {
    match sock {
        Some(s) => s.recv_from(buf).await,
        None => std::future::pending().await,
    }
}

async fn session(
    config: &NatNetConfig,
    table: &PoseTable,
    clock: &Arc<dyn Clock>,
    backoff: &mut Backoff,
) -> Result<(), String> {
    let server = resolve(&config.server)
        .await
        .map_err(|e| format!("resolving: {e}"))?;
    let local = config.local.unwrap_or(Ipv4Addr::UNSPECIFIED);
    let cmd = UdpSocket::bind((local, 0))
        .await
        .map_err(|e| format!("binding command socket: {e}"))?;
    let info = handshake(config, table, &cmd, server)
        .await
        .map_err(|e| format!("handshake: {e}"))?;
    if !info.natnet_version.is_supported() {
        return Err(format!(
            "{} {} speaks NatNet {}, supported: 3.0, 3.1, 4.0, 4.1",
            info.app_name, info.app_version, info.natnet_version
        ));
    }
    backoff.reset();
    let group = config.multicast.or(if info.multicast == Some(true) {
        info.multicast_group
    } else {
        None
    });
    let data_port = config
        .data_port
        .or(info.data_port)
        .unwrap_or(natnet::DATA_PORT);
    let data = match group {
        Some(g) => {
            let s = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, data_port))
                .await
                .map_err(|e| format!("binding data port {data_port}: {e}"))?;
            s.join_multicast_v4(g, local)
                .map_err(|e| format!("joining {g} on {local}: {e}"))?;
            Some(s)
        }
        // Unicast frames may come to the command socket; the data port is a second chance.
        None => UdpSocket::bind((local, data_port)).await.ok(),
    };
    let modeldef = natnet::encode_empty(natnet::NAT_REQUEST_MODELDEF);
    cmd.send_to(&modeldef, server)
        .await
        .map_err(|e| format!("sending MODELDEF request: {e}"))?;
    table.set_status(format!(
        "connected to {} {} (NatNet {}), {} on port {data_port}",
        info.app_name,
        info.app_version,
        info.natnet_version,
        group.map_or("unicast".to_string(), |g| format!("multicast {g}"))
    ));
    let mut st = State {
        config,
        table,
        clock,
        version: info.natnet_version,
        clock_hz: info.clock_frequency_hz,
        names: BTreeMap::new(),
        last_modeldef_request: Some(Instant::now()),
        last_frame: Instant::now(),
        frames: 0,
        errors: 0,
        last_error: None,
    };
    let keepalive = natnet::encode_empty(natnet::NAT_KEEPALIVE);
    let mut tick = tokio::time::interval(config.keepalive.max(Duration::from_millis(10)));
    let mut cbuf = vec![0u8; 65536];
    let mut dbuf = vec![0u8; 65536];
    loop {
        let timeout = st.last_frame + config.data_timeout;
        let again = tokio::select! {
            r = cmd.recv_from(&mut cbuf) => {
                let (n, from) = r.map_err(|e| format!("command socket: {e}"))?;
                // Motive may send unicast frames from its data port, not the command port.
                from.ip() == server.ip() && st.datagram(cbuf.get(..n).unwrap_or(&[]))
            }
            r = recv_opt(data.as_ref(), &mut dbuf) => {
                let (n, _) = r.map_err(|e| format!("data socket: {e}"))?;
                st.datagram(dbuf.get(..n).unwrap_or(&[]))
            }
            _ = tick.tick(), if group.is_none() => {
                cmd.send_to(&keepalive, server).await.map_err(|e| format!("keep-alive: {e}"))?;
                false
            }
            _ = tokio::time::sleep_until(timeout) => {
                table.set_status(format!("no frames from {} for {} ms, reconnecting", config.server, config.data_timeout.as_millis()));
                return Ok(());
            }
        };
        if again && st.modeldef_due() {
            st.last_modeldef_request = Some(Instant::now());
            cmd.send_to(&modeldef, server)
                .await
                .map_err(|e| format!("sending MODELDEF request: {e}"))?;
        }
    }
}
