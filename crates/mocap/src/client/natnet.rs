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
//!
//! Threads: the handshake, keep-alives, MODELDEF requests and the data time-out run on the
//! tokio task. Once connected, each socket (data port, command socket) is read by its own
//! blocking thread (`natnet-data`, `natnet-cmd`) that decodes and publishes straight into the
//! [`PoseTable`]: a tokio wake-up on a busy runtime costs up to milliseconds at the 99th
//! percentile, a thread blocked in `recv_from` tens of microseconds (docs/performance.md).
//! The threads poll a stop flag at least every [`RECV_POLL`]; the session's end or the
//! task's abort (dropping the [`SourceHandle`]) also wakes them at once with an empty
//! datagram to their own port.

use std::collections::BTreeMap;
use std::net::{IpAddr, Ipv4Addr, SocketAddr, UdpSocket as StdUdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use streamline_core::pose::PoseTable;
use streamline_core::{Clock, FrameTransform};
use tokio::net::UdpSocket;

use super::{Backoff, RECV_POLL, SourceHandle};
use crate::natnet::{self, Connect, Message, ServerInfo, Version};

/// Shortest time between two MODELDEF requests.
const MODELDEF_MIN_INTERVAL: Duration = Duration::from_secs(1);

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
        let deadline = tokio::time::Instant::now() + config.handshake_retry;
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

/// One session's decoding state, shared by the receive threads and the task.
struct State {
    server: String,
    transform: FrameTransform,
    table: PoseTable,
    clock: Arc<dyn Clock>,
    version: Version,
    clock_hz: Option<u64>,
    names: BTreeMap<i32, String>,
    last_frame: Instant,
    frames: u64,
    errors: u64,
    last_error: Option<String>,
    /// a frame named an unknown id or said the models changed: ask for MODELDEF again
    want_modeldef: bool,
    /// a receive thread's socket failed (it has ended); the session must end
    failed: Option<String>,
}

impl State {
    /// Handle one datagram: publish a frame, or take the names of a MODELDEF.
    fn datagram(&mut self, bytes: &[u8]) {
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
                        self.transform,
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
                            self.server, self.version
                        ));
                    }
                    self.want_modeldef |= unknown || changed;
                }
                Err(e) => {
                    self.errors += 1;
                    tracing::debug!(error = %e, "bad NatNet frame");
                    self.table.set_status(format!(
                        "streaming from {}, {} bad frames, last: {e}",
                        self.server, self.errors
                    ));
                    self.last_error = Some(e.to_string());
                }
            },
            _ => {
                if let Ok(Message::ModelDef(m)) = natnet::decode(bytes, self.version) {
                    self.names = m.rigid_body_names();
                }
            }
        }
    }
}

/// What the receive threads and the session task share.
struct Shared {
    state: Mutex<State>,
    /// raised by a receive thread when the task has something to do (MODELDEF, failure)
    wake: tokio::sync::Notify,
    /// set when the session ends: the threads return
    stop: AtomicBool,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // The threads never panic holding the lock; if one did, keep streaming.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// Read `sock` until told to stop: every datagram (from `peer` only, if given) goes through
/// [`State::datagram`].
fn receive(sock: StdUdpSocket, peer: Option<IpAddr>, shared: Arc<Shared>, what: &str) {
    let mut buf = vec![0u8; 65536];
    loop {
        let r = sock.recv_from(&mut buf);
        if shared.stop.load(Ordering::Acquire) {
            return;
        }
        match r {
            Ok((n, from)) => {
                if peer.is_some_and(|ip| ip != from.ip()) {
                    continue;
                }
                // Only a new wish wakes the task, not every frame while it waits to be due.
                let wake = {
                    let mut st = shared.lock();
                    let before = st.want_modeldef;
                    st.datagram(buf.get(..n).unwrap_or(&[]));
                    st.want_modeldef && !before
                };
                if wake {
                    shared.wake.notify_one();
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) => {}
            Err(e) => {
                tracing::warn!(error = %e, "natnet {what} socket failed");
                shared.lock().failed = Some(format!("{what} socket: {e}"));
                shared.wake.notify_one();
                return;
            }
        }
    }
}

/// Wake a thread blocked in `recv_from` on `sock` with an empty datagram to its own port.
fn wake(sock: &StdUdpSocket) {
    if let Ok(mut a) = sock.local_addr() {
        if a.ip().is_unspecified() {
            a.set_ip(IpAddr::V4(Ipv4Addr::LOCALHOST));
        }
        let _ = sock.send_to(&[], a);
    }
}

/// The receive threads of one session. Dropping it (the task was aborted) tells them to stop;
/// [`Receivers::shutdown`] also waits until they have, so the next session can bind the same
/// data port.
struct Receivers {
    shared: Arc<Shared>,
    threads: Vec<(std::thread::JoinHandle<()>, StdUdpSocket)>,
}

impl Receivers {
    fn new(shared: Arc<Shared>) -> Receivers {
        Receivers {
            shared,
            threads: Vec::new(),
        }
    }

    /// Read `sock` on a new thread called `name`; `what` names the socket in errors.
    fn start(
        &mut self,
        name: &str,
        what: &'static str,
        sock: StdUdpSocket,
        peer: Option<IpAddr>,
    ) -> std::io::Result<()> {
        sock.set_nonblocking(false)?;
        sock.set_read_timeout(Some(RECV_POLL))?;
        let waker = sock.try_clone()?;
        let shared = self.shared.clone();
        let thread = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || receive(sock, peer, shared, what))?;
        self.threads.push((thread, waker));
        Ok(())
    }

    fn signal_stop(&self) {
        self.shared.stop.store(true, Ordering::Release);
        for (_, w) in &self.threads {
            wake(w);
        }
    }

    /// Stop the threads and wait for them.
    async fn shutdown(mut self) {
        self.signal_stop();
        let threads: Vec<_> = self.threads.drain(..).map(|(t, _)| t).collect();
        let _ = tokio::task::spawn_blocking(move || {
            for t in threads {
                let _ = t.join();
            }
        })
        .await;
    }
}

impl Drop for Receivers {
    fn drop(&mut self) {
        self.signal_stop();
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
            let s = StdUdpSocket::bind((Ipv4Addr::UNSPECIFIED, data_port))
                .map_err(|e| format!("binding data port {data_port}: {e}"))?;
            s.join_multicast_v4(&g, &local)
                .map_err(|e| format!("joining {g} on {local}: {e}"))?;
            Some(s)
        }
        // Unicast frames may come to the command socket; the data port is a second chance.
        None => StdUdpSocket::bind((local, data_port)).ok(),
    };
    let shared = Arc::new(Shared {
        state: Mutex::new(State {
            server: config.server.clone(),
            transform: config.transform,
            table: table.clone(),
            clock: clock.clone(),
            version: info.natnet_version,
            clock_hz: info.clock_frequency_hz,
            names: BTreeMap::new(),
            last_frame: Instant::now(),
            frames: 0,
            errors: 0,
            last_error: None,
            want_modeldef: false,
            failed: None,
        }),
        wake: tokio::sync::Notify::new(),
        stop: AtomicBool::new(false),
    });
    let mut receivers = Receivers::new(shared.clone());
    let r = stream(
        config,
        table,
        server,
        cmd,
        data,
        group,
        data_port,
        &info,
        &mut receivers,
    )
    .await;
    receivers.shutdown().await;
    r
}

/// Hand the sockets to the receive threads, then keep the session alive until the data
/// time-out or a socket failure.
#[allow(clippy::too_many_arguments)]
async fn stream(
    config: &NatNetConfig,
    table: &PoseTable,
    server: SocketAddr,
    cmd: UdpSocket,
    data: Option<StdUdpSocket>,
    group: Option<Ipv4Addr>,
    data_port: u16,
    info: &ServerInfo,
    receivers: &mut Receivers,
) -> Result<(), String> {
    // The task only sends on the command socket from now on: a few bytes a second, which a
    // blocking UDP send hands to the kernel at once.
    let cmd = cmd.into_std().map_err(|e| format!("command socket: {e}"))?;
    let cmd_tx = cmd
        .try_clone()
        .map_err(|e| format!("command socket: {e}"))?;
    receivers
        .start("natnet-cmd", "command", cmd, Some(server.ip()))
        .map_err(|e| format!("starting the command receiver: {e}"))?;
    if let Some(d) = data {
        receivers
            .start("natnet-data", "data", d, None)
            .map_err(|e| format!("starting the data receiver: {e}"))?;
    }
    let shared = receivers.shared.clone();
    let modeldef = natnet::encode_empty(natnet::NAT_REQUEST_MODELDEF);
    cmd_tx
        .send_to(&modeldef, server)
        .map_err(|e| format!("sending MODELDEF request: {e}"))?;
    let mut last_modeldef_request = Instant::now();
    table.set_status(format!(
        "connected to {} {} (NatNet {}), {} on port {data_port}",
        info.app_name,
        info.app_version,
        info.natnet_version,
        group.map_or("unicast".to_string(), |g| format!("multicast {g}"))
    ));
    let keepalive = natnet::encode_empty(natnet::NAT_KEEPALIVE);
    let mut tick = tokio::time::interval(config.keepalive.max(Duration::from_millis(10)));
    loop {
        let (deadline, send) = {
            let mut st = shared.lock();
            if let Some(e) = st.failed.take() {
                return Err(e);
            }
            let next_request = last_modeldef_request + MODELDEF_MIN_INTERVAL;
            let send = st.want_modeldef && Instant::now() >= next_request;
            if send {
                st.want_modeldef = false;
            }
            let timeout = st.last_frame + config.data_timeout;
            // A request that is wanted but not yet due wakes the task when it is.
            let deadline = if st.want_modeldef {
                timeout.min(next_request)
            } else {
                timeout
            };
            (deadline, send)
        };
        if send {
            last_modeldef_request = Instant::now();
            cmd_tx
                .send_to(&modeldef, server)
                .map_err(|e| format!("sending MODELDEF request: {e}"))?;
        }
        tokio::select! {
            _ = shared.wake.notified() => {}
            _ = tick.tick(), if group.is_none() => {
                cmd_tx.send_to(&keepalive, server).map_err(|e| format!("keep-alive: {e}"))?;
            }
            _ = tokio::time::sleep_until(tokio::time::Instant::from_std(deadline)) => {
                if shared.lock().last_frame.elapsed() >= config.data_timeout {
                    table.set_status(format!("no frames from {} for {} ms, reconnecting", config.server, config.data_timeout.as_millis()));
                    return Ok(());
                }
            }
        }
    }
}
