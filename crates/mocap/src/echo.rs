//! What `streamline mocap echo` prints: per body, rate, staleness, mocap latency, dropouts.
//!
//! The first thing a user runs when the station says "no pose for cf3": given the fleet's
//! names, bodies the source never streamed are listed as missing, next to what it does stream.

use std::fmt;
use std::io::Write;
use std::time::Duration;

use streamline_core::pose::{BodyPose, BodyStats, PoseSource};
use streamline_core::{Clock, Timestamp};

/// One body's line.
#[derive(Debug, Clone, PartialEq)]
pub struct EchoLine {
    /// body name (`name/<sensor>` for VRPN sensors other than 0)
    pub body: String,
    /// whether the body was asked for (fleet config) — false for extra bodies the source streams
    pub expected: bool,
    /// statistics, `None` if never seen
    pub stats: Option<BodyStats>,
    /// latest pose, `None` if never seen
    pub pose: Option<BodyPose>,
}

/// A snapshot of a source for display.
#[derive(Debug, Clone, PartialEq)]
pub struct EchoReport {
    /// the source's status text
    pub status: String,
    /// one line per body, expected ones first (in the order given), then the rest sorted
    pub lines: Vec<EchoLine>,
    /// poses of bodies beyond the source's bound ([`streamline_core::pose::MAX_BODIES`])
    /// dropped so far
    pub bodies_refused: u64,
}

impl EchoReport {
    /// Expected bodies with no pose at all.
    pub fn missing(&self) -> Vec<&str> {
        self.lines
            .iter()
            .filter(|l| l.expected && l.stats.is_none())
            .map(|l| l.body.as_str())
            .collect()
    }
}

/// Snapshot `source` at `now`. `expected` (the fleet's names, may be empty) are always listed;
/// with `only_expected`, other bodies are left out.
pub fn echo_report(
    source: &dyn PoseSource,
    now: Timestamp,
    expected: &[String],
    only_expected: bool,
) -> EchoReport {
    let line = |body: &str, expected: bool| EchoLine {
        body: body.to_string(),
        expected,
        stats: source.stats(body, now),
        pose: source.latest(body),
    };
    let mut lines: Vec<EchoLine> = expected.iter().map(|b| line(b, true)).collect();
    if !only_expected || expected.is_empty() {
        for b in source.bodies() {
            if !expected.contains(&b) {
                lines.push(line(&b, false));
            }
        }
    }
    EchoReport {
        status: source.status(),
        lines,
        bodies_refused: source.bodies_refused(),
    }
}

impl fmt::Display for EchoReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "source: {}", self.status)?;
        if self.bodies_refused > 0 {
            writeln!(
                f,
                "warning: {} poses dropped: they named bodies beyond the {} the table keeps",
                self.bodies_refused,
                streamline_core::pose::MAX_BODIES
            )?;
        }
        writeln!(
            f,
            "{:<16} {:>8} {:>9} {:>9} {:>8} {:>9} {:>8}  {:>8} {:>8} {:>8}",
            "body",
            "rate Hz",
            "stale ms",
            "lat ms",
            "drops",
            "untracked",
            "updates",
            "x m",
            "y m",
            "z m"
        )?;
        for l in &self.lines {
            match (&l.stats, &l.pose) {
                (Some(s), Some(p)) => writeln!(
                    f,
                    "{:<16} {:>8.1} {:>9.1} {:>9} {:>8} {:>9} {:>8}  {:>8.3} {:>8.3} {:>8.3}{}",
                    l.body,
                    s.rate_hz,
                    s.staleness.as_secs_f64() * 1e3,
                    s.mocap_latency
                        .map_or("-".to_string(), |d| format!("{:.2}", d.as_secs_f64() * 1e3)),
                    s.dropouts,
                    s.untracked,
                    s.updates,
                    p.position.x,
                    p.position.y,
                    p.position.z,
                    if p.tracked { "" } else { "  NOT TRACKED" }
                )?,
                _ => writeln!(f, "{:<16} no pose received", l.body)?,
            }
        }
        Ok(())
    }
}

/// Print an [`EchoReport`] of `source` to `out` every `interval`, until `duration` has passed or
/// `stop` resolves (Ctrl-C in the CLI); the last report is printed on the way out. Returns it.
#[allow(clippy::too_many_arguments)]
pub async fn echo_until<W: Write>(
    source: &dyn PoseSource,
    clock: &dyn Clock,
    expected: &[String],
    only_expected: bool,
    interval: Duration,
    duration: Option<Duration>,
    stop: impl std::future::Future<Output = ()>,
    mut out: W,
) -> std::io::Result<EchoReport> {
    let end = duration.map(|d| tokio::time::Instant::now() + d);
    let mut tick = tokio::time::interval(interval.max(Duration::from_millis(10)));
    tick.tick().await;
    tokio::pin!(stop);
    loop {
        let done = tokio::select! {
            _ = tick.tick() => end.is_some_and(|e| tokio::time::Instant::now() >= e),
            _ = &mut stop => true,
        };
        let report = echo_report(source, clock.now(), expected, only_expected);
        write!(out, "{report}")?;
        out.flush()?;
        if done {
            return Ok(report);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use streamline_core::pose::{PoseFrame, PoseTable, Quaternion, Vec3};

    #[test]
    fn lists_missing_expected_bodies_and_extras() {
        let t = PoseTable::new();
        for ms in [0u64, 10, 20] {
            t.publish(PoseFrame::single(
                "cf1",
                BodyPose::tracked(
                    Vec3::new(1.0, 2.0, 0.5),
                    Quaternion::IDENTITY,
                    Timestamp::from_millis(ms),
                ),
            ));
        }
        t.publish(PoseFrame::single(
            "wand",
            BodyPose::tracked(
                Vec3::default(),
                Quaternion::IDENTITY,
                Timestamp::from_millis(5),
            ),
        ));
        let expected = vec!["cf1".to_string(), "cf3".to_string()];
        let r = echo_report(&t, Timestamp::from_millis(30), &expected, false);
        assert_eq!(r.missing(), ["cf3"]);
        assert_eq!(
            r.lines.iter().map(|l| l.body.as_str()).collect::<Vec<_>>(),
            ["cf1", "cf3", "wand"]
        );
        let text = r.to_string();
        assert!(text.contains("cf3              no pose received"), "{text}");
        assert!(text.contains("100.0"), "rate of cf1 is 100 Hz: {text}");
        let only = echo_report(&t, Timestamp::from_millis(30), &expected, true);
        assert_eq!(only.lines.len(), 2);
    }

    #[tokio::test]
    async fn echo_until_stops_after_its_duration() {
        let t = PoseTable::new();
        let clock = streamline_core::VirtualClock::new();
        let mut out = Vec::new();
        let r = echo_until(
            &t,
            &clock,
            &["cf3".into()],
            true,
            Duration::from_millis(10),
            Some(Duration::from_millis(35)),
            std::future::pending(),
            &mut out,
        )
        .await
        .unwrap();
        assert_eq!(r.missing(), ["cf3"]);
        let text = String::from_utf8(out).unwrap();
        let n = text.matches("source: starting").count();
        // About 4 reports; a loaded machine may skip ticks, never add any.
        assert!(
            (1..=5).contains(&n),
            "{n} reports in 35 ms at 10 ms:\n{text}"
        );
    }
}
