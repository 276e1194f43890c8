//! Turning a [`SourceUri`] into a running source, and recording one, so the CLI's
//! `mocap echo` / `mocap record` stay thin.

use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

use streamline_core::pose::{PoseFrame, PoseSource, PoseTable};
use streamline_core::{Clock, FrameTransform};
use thiserror::Error;

use crate::client::natnet::NatNetConfig;
use crate::client::vrpn::VrpnConfig;
use crate::client::{SourceHandle, natnet as natnet_client, vrpn as vrpn_client};
use crate::error::DecodeError;
use crate::recording::Recorder;
use crate::replay::{self, Replay};
use crate::uri::{SourceUri, UriError};

/// Why a source could not be started.
///
/// The cause is part of each message and deliberately not also the `source()`: a reporter
/// that prints the chain (anyhow's `{:#}`) would say it twice.
#[derive(Debug, Error)]
pub enum SourceError {
    /// the URI did not parse
    #[error(transparent)]
    Uri(#[from] UriError),
    /// a replay file could not be read
    #[error("reading {path}: {error}")]
    Read {
        /// the file
        path: String,
        /// the IO error
        error: std::io::Error,
    },
    /// a replay file did not decode
    #[error("decoding {path}: {error}")]
    Decode {
        /// the file
        path: String,
        /// where and why
        error: DecodeError,
    },
}

/// Reads a whole file for a `replay://` source; the binary passes `std::fs::read`, so this
/// crate itself never opens files (only the CLI reads arbitrary files).
pub type ReadFile<'a> = &'a dyn Fn(&str) -> std::io::Result<Vec<u8>>;

/// Start the source `uri` names on the current tokio runtime.
///
/// A `replay://` recording cut short plays the frames before the cut; the cut is logged as a
/// warning and shown in the source's status.
///
/// `trackers`, when not empty, adds to the VRPN tracker filter (the fleet's names). `clock`
/// stamps receive times. `sim` gives a handle with no task: the simulator publishes into
/// [`SourceHandle::table`]. A `replay://` file is read through `read`.
pub fn source_from_uri(
    uri: &str,
    trackers: &[String],
    clock: Arc<dyn Clock>,
    read: ReadFile<'_>,
) -> Result<SourceHandle, SourceError> {
    let parsed: SourceUri = uri.parse()?;
    source_from(&parsed, trackers, clock, read)
}

/// [`source_from_uri`] for an already parsed URI.
pub fn source_from(
    uri: &SourceUri,
    trackers: &[String],
    clock: Arc<dyn Clock>,
    read: ReadFile<'_>,
) -> Result<SourceHandle, SourceError> {
    match uri {
        SourceUri::Vrpn(u) => {
            let mut c = VrpnConfig::new(format!("{}:{}", bracket(&u.host), u.port));
            c.trackers = u.trackers.iter().chain(trackers).cloned().collect();
            c.transform = u.frame;
            Ok(vrpn_client::spawn(c, clock))
        }
        SourceUri::NatNet(u) => {
            let mut c = NatNetConfig::new(format!("{}:{}", bracket(&u.host), u.port));
            c.local = u.local;
            c.multicast = u.multicast;
            c.data_port = u.data_port;
            c.transform = u.frame;
            Ok(natnet_client::spawn(c, clock))
        }
        SourceUri::Replay(u) => {
            let bytes = read(&u.path).map_err(|error| SourceError::Read {
                path: u.path.clone(),
                error,
            })?;
            let r = load_replay(&bytes, u.frame).map_err(|error| SourceError::Decode {
                path: u.path.clone(),
                error,
            })?;
            if let Some(cut) = r.cut() {
                tracing::warn!(
                    "{}: recording cut at byte {} ({cut}); replaying the {} whole frames before it",
                    u.path,
                    cut.offset(),
                    r.frames().len()
                );
            }
            let table = PoseTable::new();
            let task = replay::spawn_realtime(r, table.clone(), clock, u.speed, u.repeat);
            Ok(SourceHandle::new(table, Some(task)))
        }
        SourceUri::Sim => {
            let table = PoseTable::new();
            table.set_status("sim: poses come from the simulated fleet");
            Ok(SourceHandle::new(table, None))
        }
    }
}

fn load_replay(bytes: &[u8], frame: FrameTransform) -> Result<Replay, DecodeError> {
    Replay::from_bytes(bytes, frame)
}

fn bracket(h: &str) -> String {
    if h.contains(':') {
        format!("[{h}]")
    } else {
        h.to_string()
    }
}

/// Record every frame `source` delivers into `out` (our recording format) for `duration` (or
/// until `stop` resolves), draining every `poll`. Returns the frames written.
pub async fn record<W: Write>(
    source: &dyn PoseSource,
    out: W,
    duration: Option<Duration>,
    poll: Duration,
    stop: impl std::future::Future<Output = ()>,
) -> std::io::Result<u64> {
    let mut rec = Recorder::new(out)?;
    let mut frames: Vec<PoseFrame> = Vec::new();
    let end = duration.map(|d| tokio::time::Instant::now() + d);
    let mut tick = tokio::time::interval(poll.max(Duration::from_millis(1)));
    tokio::pin!(stop);
    loop {
        let done = tokio::select! {
            _ = tick.tick() => end.is_some_and(|e| tokio::time::Instant::now() >= e),
            _ = &mut stop => true,
        };
        source.drain_frames(&mut frames);
        for f in frames.drain(..) {
            rec.write_frame(&f)?;
        }
        if done {
            break;
        }
    }
    let n = rec.frames();
    rec.finish()?;
    Ok(n)
}
