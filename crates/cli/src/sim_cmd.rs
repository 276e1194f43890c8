//! `streamline sim ...`: the simulated fleet.

use std::io::Write;
use std::net::IpAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use streamline_core::Clock;
use streamline_radio::MonotonicClock;
use streamline_sim::agent::{DEFAULT_PROTOCOL_VERSION, MIN_PROTOCOL_VERSION};
use streamline_sim::{AgentConfig, Fleet, FleetConfig, UdpServer, UdpServerConfig};

/// What `sim serve` was asked for.
pub struct ServeRequest {
    pub count: usize,
    pub base_port: u16,
    pub bind: IpAddr,
    pub scenario: Option<PathBuf>,
    pub seed: u64,
    pub protocol_version: u8,
    pub duration: Option<f64>,
}

/// `sim serve`: one simulated Crazyflie per UDP port until killed (or `--duration` elapses).
pub fn serve(req: &ServeRequest, out: &mut dyn Write) -> Result<()> {
    // A scenario decides how many Crazyflies there are and where they stand.
    let (count, starts, names) = match &req.scenario {
        Some(path) => {
            let s = streamline_station::config::load(path).map_err(|e| anyhow::anyhow!("{e}"))?;
            let starts: Vec<[f64; 3]> = s
                .agents()
                .iter()
                .map(|a| [a.start.x, a.start.y, 0.0])
                .collect();
            let names: Vec<String> = s.agents().iter().map(|a| a.id.clone()).collect();
            (starts.len(), starts, names)
        }
        None => (
            req.count,
            Vec::new(),
            (1..=req.count).map(|k| format!("cf{k}")).collect(),
        ),
    };
    if count == 0 || count > 254 {
        bail!("--count must be 1..=254 (one low address byte per Crazyflie), got {count}");
    }
    if !(MIN_PROTOCOL_VERSION..=DEFAULT_PROTOCOL_VERSION).contains(&req.protocol_version) {
        bail!(
            "--protocol-version must be {MIN_PROTOCOL_VERSION}..={DEFAULT_PROTOCOL_VERSION}, got {}",
            req.protocol_version
        );
    }
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let fleet = Fleet::new(
        FleetConfig {
            count,
            seed: req.seed,
            starts_m: starts,
            agent: AgentConfig {
                protocol_version: req.protocol_version,
                ..AgentConfig::default()
            },
            ..FleetConfig::default()
        },
        clock.now(),
    );
    let config = UdpServerConfig {
        bind: req.bind,
        base_port: req.base_port,
        ..UdpServerConfig::default()
    };
    let mut server = UdpServer::bind(&config, fleet, clock).context("starting the UDP server")?;
    for (name, a) in names.iter().zip(server.local_addrs()) {
        writeln!(out, "{name} udp://{a}")?;
    }
    out.flush()?;
    let stop = Arc::new(AtomicBool::new(false));
    if let Some(secs) = req.duration {
        if !secs.is_finite() || secs < 0.0 {
            bail!("--duration must be a non-negative number of seconds, got {secs}");
        }
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs_f64(secs));
            stop.store(true, Ordering::Relaxed);
        });
    }
    server.run(&stop);
    let s = server.stats();
    writeln!(
        out,
        "served {} datagrams in, {} out, {} malformed",
        s.received, s.sent, s.malformed
    )?;
    Ok(())
}
