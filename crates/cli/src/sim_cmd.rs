//! `streamline sim ...`: the simulated fleet.

use std::io::Write;
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use streamline_core::Clock;
use streamline_mocap::server::VrpnServer;
use streamline_mocap::vrpn::PosQuat;
use streamline_radio::MonotonicClock;
use streamline_sim::agent::{DEFAULT_PROTOCOL_VERSION, MIN_PROTOCOL_VERSION};
use streamline_sim::mocap::BodyConfig;
use streamline_sim::{
    AgentConfig, Fleet, FleetConfig, MocapConfig, SimMocap, UdpServer, UdpServerConfig,
};

/// What `sim serve` was asked for.
pub struct ServeRequest {
    pub count: usize,
    pub base_port: u16,
    pub bind: IpAddr,
    pub scenario: Option<PathBuf>,
    pub seed: u64,
    pub protocol_version: u8,
    pub duration: Option<f64>,
    /// Also serve the fleet's simulated mocap over VRPN (TCP) on this port (0: any free one).
    pub mocap_port: Option<u16>,
}

/// `sim serve`: one simulated Crazyflie per UDP port until killed (or `--duration` elapses).
pub fn serve(req: &ServeRequest, out: &mut dyn Write) -> Result<()> {
    // Refused before anything is bound or printed (1e20 used to panic the timer thread and
    // leave the server running forever).
    let duration = req
        .duration
        .map(|s| crate::seconds("--duration", s))
        .transpose()?;
    // A scenario decides how many Crazyflies there are and where they stand.
    let (count, starts, names, bodies, mocap_config) = match &req.scenario {
        Some(path) => {
            let s = crate::load_scenario(path)?;
            let starts: Vec<[f64; 3]> = s
                .agents()
                .iter()
                .map(|a| [a.start.x, a.start.y, 0.0])
                .collect();
            let names: Vec<String> = s.agents().iter().map(|a| a.id.clone()).collect();
            let bodies: Vec<String> = s
                .agents()
                .iter()
                .map(|a| {
                    s.fleet()
                        .get(&a.id)
                        .map_or_else(|| a.id.clone(), |cf| cf.rigid_body.clone())
                })
                .collect();
            let sim = s.simulation();
            let mocap = MocapConfig {
                rate_hz: sim.mocap_rate_hz,
                latency: Duration::try_from_secs_f64(sim.mocap_latency_s)
                    .context("simulation.mocap_latency_s is not a duration")?,
                seed: req.seed,
                body: BodyConfig {
                    noise_m: sim.mocap_noise_m,
                    dropout: sim.mocap_dropout_ratio,
                    ..BodyConfig::default()
                },
            };
            (starts.len(), starts, names, bodies, mocap)
        }
        None => {
            let names: Vec<String> = (1..=req.count).map(|k| format!("cf{k}")).collect();
            (
                req.count,
                Vec::new(),
                names.clone(),
                names,
                MocapConfig {
                    seed: req.seed,
                    ..MocapConfig::default()
                },
            )
        }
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
    let mut server =
        UdpServer::bind(&config, fleet, clock.clone()).context("starting the UDP server")?;
    for (name, a) in names.iter().zip(server.local_addrs()) {
        writeln!(out, "{name} udp://{a}")?;
    }
    let stop = Arc::new(AtomicBool::new(false));
    let mocap_thread = match req.mocap_port {
        Some(port) => {
            let addr = SocketAddr::new(req.bind, port);
            let vrpn = VrpnServer::bind(addr)
                .with_context(|| format!("cannot serve VRPN on tcp {addr}"))?;
            writeln!(out, "mocap vrpn://{}", vrpn.local_addr()?)?;
            let mut mocap = SimMocap::new(mocap_config, clock.now());
            for (body, agent) in bodies.iter().zip(server.fleet().agents()) {
                mocap.add_body(body, agent.clone());
            }
            Some(spawn_mocap(vrpn, mocap, clock.clone(), stop.clone())?)
        }
        None => None,
    };
    out.flush()?;
    if let Some(d) = duration {
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(d);
            stop.store(true, Ordering::Relaxed);
        });
    }
    server.run(&stop);
    stop.store(true, Ordering::Relaxed);
    if let Some(t) = mocap_thread {
        let _ = t.join();
    }
    let s = server.stats();
    writeln!(
        out,
        "served {} datagrams in, {} out, {} malformed",
        s.received, s.sent, s.malformed
    )?;
    Ok(())
}

/// The simulated mocap on its own thread: every millisecond, the frames that became available
/// go out as VRPN Pos_Quat reports, stamped with the wall clock as a real server stamps them.
fn spawn_mocap(
    mut vrpn: VrpnServer,
    mut mocap: SimMocap,
    clock: Arc<dyn Clock>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("streamline-sim-mocap".into())
        .spawn(move || {
            let mut reports: Vec<(String, PosQuat)> = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                let wall = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .unwrap_or_default();
                for frame in mocap.poll(clock.now()) {
                    reports.clear();
                    reports.extend(frame.bodies.iter().map(|b| {
                        (
                            b.name.clone(),
                            PosQuat {
                                sensor: 0,
                                position: b.position,
                                quat: b.orientation,
                            },
                        )
                    }));
                    let named: Vec<(&str, PosQuat)> =
                        reports.iter().map(|(n, r)| (n.as_str(), *r)).collect();
                    vrpn.publish(wall, &named);
                }
                vrpn.poll(wall);
                std::thread::sleep(Duration::from_millis(1));
            }
        })
}
