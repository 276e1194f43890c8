//! VRPN tracker client over TCP only, with reconnect and back-off.
//!
//! Threads: connecting and the back-off run on the tokio task; once connected, a blocking
//! thread (`vrpn-recv`) reads the stream, decodes and publishes straight into the
//! [`PoseTable`], so a report does not wait for a tokio wake-up (docs/performance.md). The
//! thread looks at its stop flag at least every [`RECV_POLL`]; the task's abort (dropping the
//! [`SourceHandle`]) also shuts the socket down, which wakes it at once.

use std::io::Read;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use streamline_core::pose::{BodyPose, NamedPose, PoseFrame, PoseTable, Quaternion, Vec3};
use streamline_core::{Clock, FrameTransform};
use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;

use super::{Backoff, RECV_POLL, SourceHandle};
use crate::vrpn::{self, Event, Session};

/// How to reach a VRPN server and what to keep.
#[derive(Debug, Clone, PartialEq)]
pub struct VrpnConfig {
    /// `host:port` of the server
    pub server: String,
    /// tracker names to publish; empty = every tracker that sends Pos_Quat reports
    pub trackers: Vec<String>,
    /// frame conversion of positions and orientations
    pub transform: FrameTransform,
    /// reconnect back-off
    pub backoff: Backoff,
    /// give up a connection attempt after this long
    pub connect_timeout: Duration,
    /// drop a connection that delivered nothing for this long (server hung)
    pub idle_timeout: Duration,
}

impl VrpnConfig {
    /// Defaults for `server`: all trackers, z up, 100 ms..5 s back-off, 2 s connect and 5 s
    /// idle time-outs.
    pub fn new(server: impl Into<String>) -> VrpnConfig {
        VrpnConfig {
            server: server.into(),
            trackers: Vec::new(),
            transform: FrameTransform::Identity,
            backoff: Backoff::default(),
            connect_timeout: Duration::from_secs(2),
            idle_timeout: Duration::from_secs(5),
        }
    }
}

/// Start the client on the current tokio runtime.
pub fn spawn(config: VrpnConfig, clock: Arc<dyn Clock>) -> SourceHandle {
    let table = PoseTable::new();
    let task = tokio::spawn(run(config, table.clone(), clock));
    SourceHandle::new(table, Some(task))
}

/// Why a connection ended.
#[derive(Debug)]
enum End {
    Io(std::io::Error),
    Decode(crate::DecodeError),
    Closed,
    Idle,
}

impl std::fmt::Display for End {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            End::Io(e) => write!(f, "{e}"),
            End::Decode(e) => write!(f, "{e}"),
            End::Closed => f.write_str("server closed the connection"),
            End::Idle => f.write_str("no data"),
        }
    }
}

/// The client loop: connect, stream, and on any failure wait and reconnect. Runs until the
/// task is aborted.
pub async fn run(config: VrpnConfig, table: PoseTable, clock: Arc<dyn Clock>) {
    let mut backoff = config.backoff;
    loop {
        table.set_status(format!("connecting to {}", config.server));
        let attempt =
            tokio::time::timeout(config.connect_timeout, TcpStream::connect(&config.server)).await;
        let end = match attempt {
            Ok(Ok(stream)) => {
                let _ = stream.set_nodelay(true);
                session(stream, &config, &table, &clock, &mut backoff).await
            }
            Ok(Err(e)) => End::Io(e),
            Err(_) => End::Io(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "connect timed out",
            )),
        };
        let delay = backoff.next_delay();
        tracing::warn!(server = %config.server, error = %end, retry_ms = delay.as_millis() as u64, "vrpn connection ended");
        table.set_status(format!(
            "disconnected from {}: {end}; retrying in {} ms",
            config.server,
            delay.as_millis()
        ));
        tokio::time::sleep(delay).await;
    }
}

/// Tells the receive thread to stop when dropped: on the session's end and on the task's
/// abort.
struct StopOnDrop {
    stop: Arc<AtomicBool>,
    stream: std::net::TcpStream,
}

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }
}

async fn session(
    mut stream: TcpStream,
    config: &VrpnConfig,
    table: &PoseTable,
    clock: &Arc<dyn Clock>,
    backoff: &mut Backoff,
) -> End {
    if let Err(e) = stream.write_all(&vrpn::client_cookie()).await {
        return End::Io(e);
    }
    let blocking = stream.into_std().and_then(|s| {
        s.set_nonblocking(false)?;
        s.set_read_timeout(Some(RECV_POLL))?;
        let other = s.try_clone()?;
        Ok((s, other))
    });
    let (stream, other) = match blocking {
        Ok(s) => s,
        Err(e) => return End::Io(e),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let _guard = StopOnDrop {
        stop: stop.clone(),
        stream: other,
    };
    let (tx, rx) = tokio::sync::oneshot::channel();
    let (config, table, clock) = (config.clone(), table.clone(), clock.clone());
    let spawned = std::thread::Builder::new()
        .name("vrpn-recv".into())
        .spawn(move || {
            let _ = tx.send(receive(stream, &config, &table, &clock, &stop));
        });
    if let Err(e) = spawned {
        return End::Io(e);
    }
    // The thread always answers; a closed channel would mean it panicked.
    let (end, announced) = rx.await.unwrap_or((End::Closed, false));
    if announced {
        // The peer was a real VRPN server: later failures back off from the minimum again.
        backoff.reset();
    }
    end
}

/// Read and publish until the connection ends or `stop` is set; whether the server's cookie
/// was read.
fn receive(
    mut stream: std::net::TcpStream,
    config: &VrpnConfig,
    table: &PoseTable,
    clock: &Arc<dyn Clock>,
    stop: &AtomicBool,
) -> (End, bool) {
    let mut s = Session::new();
    let mut buf = vec![0u8; 16 * 1024];
    let mut announced = false;
    let mut last_data = Instant::now();
    loop {
        let r = stream.read(&mut buf);
        if stop.load(Ordering::Acquire) {
            return (End::Closed, announced);
        }
        let n = match r {
            Ok(0) => return (End::Closed, announced),
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                if last_data.elapsed() >= config.idle_timeout {
                    return (End::Idle, announced);
                }
                continue;
            }
            Err(e) => return (End::Io(e), announced),
        };
        last_data = Instant::now();
        let received = clock.now();
        s.feed(buf.get(..n).unwrap_or(&[]));
        loop {
            match s.poll() {
                Ok(None) => break,
                Ok(Some(Event::Tracker {
                    tracker,
                    report,
                    time_s,
                })) => {
                    if !config.trackers.is_empty() && !config.trackers.contains(&tracker) {
                        continue;
                    }
                    let [x, y, z] = report.position;
                    let [qx, qy, qz, qw] = report.quat;
                    let mut pose = BodyPose {
                        position: Vec3::new(x, y, z),
                        orientation: Quaternion::new(qx, qy, qz, qw),
                        mocap_time_s: time_s,
                        received,
                        frame: None,
                        tracked: true,
                        mean_error_m: None,
                        mocap_latency: None,
                    };
                    config.transform.apply(&mut pose);
                    table.publish(PoseFrame {
                        received,
                        frame: None,
                        mocap_time_s: time_s,
                        bodies: vec![NamedPose {
                            name: tracker,
                            sensor: report.sensor,
                            pose,
                        }],
                    });
                }
                Ok(Some(_)) => {}
                Err(e) => return (End::Decode(e), announced),
            }
        }
        if let (false, Some(c)) = (announced, s.cookie()) {
            announced = true;
            table.set_status(format!(
                "connected to {} (VRPN {})",
                config.server, c.version
            ));
        }
    }
}
