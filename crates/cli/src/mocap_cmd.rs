//! `streamline mocap ...`: check what the motion-capture system streams, record it.

use std::io::{BufWriter, Write};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use streamline_core::Clock;
use streamline_core::pose::PoseSource;
use streamline_mocap::echo::echo_until;
use streamline_mocap::source::{record as record_source, source_from_uri};
use streamline_radio::MonotonicClock;

/// Shortest `mocap echo --interval`: a report every 10 ms is already more than a terminal shows.
const MIN_INTERVAL: Duration = Duration::from_millis(10);
/// Longest `mocap echo --interval`: one hour.
const MAX_INTERVAL: Duration = Duration::from_secs(3600);

/// The rigid-body names of the enabled Crazyflies of a fleet file.
pub fn fleet_bodies(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read fleet file {}", path.display()))?;
    let fleet = streamline_station::config::parse_fleet(&text, &path.display().to_string())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(fleet
        .crazyflies()
        .iter()
        .filter(|cf| cf.enabled)
        .map(|cf| cf.rigid_body.clone())
        .collect())
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

async fn ctrl_c() {
    // Without a signal handler the command still ends at --duration.
    if tokio::signal::ctrl_c().await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// `mocap echo`: print every body (or only `bodies`) with rate, latency and dropouts until
/// Ctrl-C or `duration`. Fails when an expected body never showed up.
pub fn echo(
    source: &str,
    bodies: &[String],
    interval: Duration,
    duration: Option<Duration>,
    out: &mut dyn Write,
) -> Result<()> {
    if !(MIN_INTERVAL..=MAX_INTERVAL).contains(&interval) {
        anyhow::bail!(
            "--interval {}: expected {}..={} seconds between reports",
            interval.as_secs_f64(),
            MIN_INTERVAL.as_secs_f64(),
            MAX_INTERVAL.as_secs_f64()
        );
    }
    let rt = runtime()?;
    rt.block_on(async {
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
        let handle = source_from_uri(source, bodies, clock.clone(), &|p| std::fs::read(p))
            // The source's errors name the URI (or the file) already.
            .context("cannot start the mocap source")?;
        let report = echo_until(
            handle.table(),
            &*clock,
            bodies,
            !bodies.is_empty(),
            interval,
            duration,
            ctrl_c(),
            &mut *out,
        )
        .await?;
        if bodies.is_empty() && report.lines.iter().all(|l| l.stats.is_none()) {
            anyhow::bail!(
                "no rigid body received from {source} ({}): check the address, that the mocap \
                 software streams (VRPN server or NatNet streaming enabled) and the firewall",
                report.status
            );
        }
        let missing = report.missing();
        if !missing.is_empty() {
            anyhow::bail!(
                "no pose for {} from {source}: check the rigid-body names in the mocap software \
                 and that it streams to this machine",
                missing.join(", ")
            );
        }
        Ok(())
    })
}

/// `mocap record`: write every frame of `source` to `file` (Streamline's recording format,
/// replayable as `replay://FILE`) until Ctrl-C or `duration`. Recording nothing is an error
/// (the file, a header only, is removed): it names the source, how long it listened and what
/// to check.
pub fn record(
    source: &str,
    file: &Path,
    duration: Option<Duration>,
    out: &mut dyn Write,
) -> Result<()> {
    let rt = runtime()?;
    let f = std::fs::File::create(file)
        .with_context(|| format!("cannot create recording {}", file.display()))?;
    let started = std::time::Instant::now();
    let (n, status) = rt.block_on(async {
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
        let handle = source_from_uri(source, &[], clock, &|p| std::fs::read(p))
            // The source's errors name the URI (or the file) already.
            .context("cannot start the mocap source")?;
        let n = record_source(
            handle.table(),
            BufWriter::new(f),
            duration,
            Duration::from_millis(10),
            ctrl_c(),
        )
        .await
        .with_context(|| format!("writing {}", file.display()))?;
        anyhow::Ok((n, handle.status()))
    })?;
    if n == 0 {
        let _ = std::fs::remove_file(file);
        anyhow::bail!(
            "nothing received from {source} in {:.1} s ({status}), so no recording was written \
             to {}: check the address and port, that the mocap software streams (VRPN server \
             or NatNet streaming enabled, rigid bodies selected) and the firewall; \
             `streamline mocap echo {source}` shows what arrives",
            started.elapsed().as_secs_f64(),
            file.display()
        );
    }
    writeln!(
        out,
        "{n} frames recorded to {} (replay with replay://{})",
        file.display(),
        file.display()
    )?;
    Ok(())
}
