//! The tokio clients: sockets and time around the sans-IO codecs.
//!
//! Each client runs on a tokio task that connects and supervises, and hands each connected
//! socket to a blocking receive thread that decodes and publishes into a [`PoseTable`]; a
//! [`SourceHandle`] owns the task (dropping it stops the task and its threads) and is the
//! [`PoseSource`] the loop reads.
//! Receive times come from a [`Clock`] handed in, so the station can stamp mocap and radio on
//! one time line; [`StdClock`] is the default.

use std::sync::Arc;
use std::time::{Duration, Instant};

use streamline_core::pose::{BodyPose, BodyStats, PoseFrame, PoseSource, PoseTable};
use streamline_core::{Clock, Timestamp};

pub mod natnet;
pub mod vrpn;

/// Longest a receive thread blocks in `recv_from` / `read` before it looks at its stop flag
/// again; stopping is normally immediate (the thread is woken), this is the bound.
pub const RECV_POLL: Duration = Duration::from_millis(50);

/// Monotonic real time since the clock was made (`std::time::Instant`), for the edges that
/// have no station clock to share.
#[derive(Debug, Clone, Copy)]
pub struct StdClock {
    epoch: Instant,
}

impl StdClock {
    /// A clock reading zero now.
    pub fn new() -> StdClock {
        StdClock {
            epoch: Instant::now(),
        }
    }

    /// A shareable clock reading zero now.
    pub fn shared() -> Arc<dyn Clock> {
        Arc::new(StdClock::new())
    }
}

impl Default for StdClock {
    fn default() -> Self {
        StdClock::new()
    }
}

impl Clock for StdClock {
    fn now(&self) -> Timestamp {
        Timestamp::from_nanos(u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX))
    }

    fn sleep(&self, d: Duration) {
        std::thread::sleep(d);
    }
}

/// Reconnect back-off: doubles from `min` to `max`, reset after a good connection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backoff {
    /// first delay
    pub min: Duration,
    /// largest delay
    pub max: Duration,
    current: Duration,
}

impl Backoff {
    /// A back-off from `min` to `max`.
    pub fn new(min: Duration, max: Duration) -> Backoff {
        Backoff {
            min,
            max: max.max(min),
            current: min,
        }
    }

    /// The delay to wait now; the next one is twice as long (up to `max`).
    pub fn next_delay(&mut self) -> Duration {
        let d = self.current;
        self.current = (self.current * 2).min(self.max);
        d
    }

    /// Back to `min` (after a connection that worked).
    pub fn reset(&mut self) {
        self.current = self.min;
    }
}

impl Default for Backoff {
    /// 100 ms doubling to 5 s.
    fn default() -> Self {
        Backoff::new(Duration::from_millis(100), Duration::from_secs(5))
    }
}

/// A running source: the table it publishes into and the task feeding it (aborted on drop).
#[derive(Debug)]
pub struct SourceHandle {
    table: PoseTable,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl SourceHandle {
    /// A handle over `table` fed by `task` (none: fed from outside, e.g. by the simulator).
    pub fn new(table: PoseTable, task: Option<tokio::task::JoinHandle<()>>) -> SourceHandle {
        SourceHandle { table, task }
    }

    /// The table the source writes (to feed it from outside, or to share it).
    pub fn table(&self) -> &PoseTable {
        &self.table
    }

    /// Whether the feeding task has ended (replay finished, fatal error).
    pub fn is_finished(&self) -> bool {
        self.task.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Wait until the feeding task ends (replay), or forever if it never does.
    pub async fn join(&mut self) {
        if let Some(t) = self.task.as_mut() {
            let _ = t.await;
        }
    }
}

impl Drop for SourceHandle {
    fn drop(&mut self) {
        if let Some(t) = &self.task {
            t.abort();
        }
    }
}

impl PoseSource for SourceHandle {
    fn latest(&self, body: &str) -> Option<BodyPose> {
        self.table.latest(body)
    }
    fn bodies(&self) -> Vec<String> {
        self.table.bodies()
    }
    fn stats(&self, body: &str, now: Timestamp) -> Option<BodyStats> {
        self.table.stats(body, now)
    }
    fn drain_frames(&self, out: &mut Vec<PoseFrame>) {
        self.table.drain_frames(out)
    }
    fn frames_dropped(&self) -> u64 {
        self.table.frames_dropped()
    }
    fn bodies_refused(&self) -> u64 {
        self.table.bodies_refused()
    }
    fn status(&self) -> String {
        self.table.status()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_millis(350));
        let got: Vec<_> = (0..4).map(|_| b.next_delay().as_millis()).collect();
        assert_eq!(got, [100, 200, 350, 350]);
        b.reset();
        assert_eq!(b.next_delay(), Duration::from_millis(100));
    }
}
