//! `streamline fly --live`: the real-time loop of the dry run, flown against real dongles
//! (`radio://N/...`, through `rusb`), Crazyflies served over UDP (`udp://HOST:PORT`, e.g.
//! `streamline sim serve`) and the scenario's `[mocap]` source instead of the simulator.
//!
//! In order, and nothing flies unless every step passes:
//!
//! 1. the scenario passes `streamline check` (its report is printed; a refusal ends here);
//! 2. the live configuration resolves: a `[mocap]` source whose URI parses (a `replay://`
//!    source only with `udp://` simulators, never real Crazyflies), every URI parses (no two
//!    agents share a packed external-pose id: validation refuses that, for every command);
//! 3. what will fly is printed (Crazyflies, dongles, UDP links, mocap source and trackers) and
//!    the user types `yes` (`--yes` skips this; without it a non-terminal stdin refuses);
//! 4. the dongles are opened (a missing one is "no Crazyradio found", before any file is
//!    written), the UDP sockets, then the mocap source;
//! 5. the loop flies as in the real-time dry run: a first Ctrl-C, SIGTERM, SIGHUP or SIGQUIT
//!    lands everyone in place, a second one stops the motors (the handlers are installed
//!    before the radio threads start). A flight that never reached its mission (a link or a
//!    rigid body missing after the connect timeout) exits 3 with the mocap client's status;
//!    the other exit codes are [`Outcome`]'s. Scripted failures of the timeline are not acted
//!    out: nothing can make a real Crazyflie fail on cue, so the records only say when they
//!    were due.

use std::io::BufRead;

use anyhow::anyhow;
use streamline_mocap::uri::SourceUri;
use streamline_radio::{Dongle, RusbBackend, UdpUri, UsbError, open_by_index, open_by_serial};

use super::*;

/// One radio agent's place on the air.
struct RadioAgent {
    agent: AgentIndex,
    target: Target,
}

/// One dongle of a live flight.
struct LiveDongle {
    /// The URI's dongle part as written (`0`, a serial).
    part: String,
    dongle: Dongle,
    kind: DongleKind,
    agents: Vec<RadioAgent>,
    /// (channel, data rate) its Crazyflies use, for broadcasts.
    channels: Vec<(u8, DataRate)>,
}

/// The dongles, UDP links and mocap source of a live flight, resolved from the scenario.
struct LivePlan {
    dongles: Vec<LiveDongle>,
    udp: Vec<(AgentIndex, UdpUri)>,
    packed_ids: Vec<u8>,
    mocap: SourceUri,
    trackers: Vec<String>,
}

/// Resolve what a live flight of `s` needs, refusing what cannot fly.
fn plan(s: &Scenario) -> anyhow::Result<LivePlan> {
    let m = s.mocap().ok_or_else(|| {
        anyhow!(
            "{}: no mocap source for live flight: add a [mocap] table with source = \
             \"vrpn://HOST\" (or natnet://, replay://) to the scenario (docs/scenarios.md)",
            s.file()
        )
    })?;
    let mut mocap: SourceUri = m
        .source
        .parse()
        .map_err(|e| anyhow!("{}: mocap.source: {e}", s.file()))?;
    if m.transform != streamline_core::FrameTransform::Identity {
        match &mut mocap {
            SourceUri::Vrpn(u) => u.frame = m.transform,
            SourceUri::NatNet(u) => u.frame = m.transform,
            SourceUri::Replay(u) => u.frame = m.transform,
            SourceUri::Sim => {}
        }
    }
    let mut dongles: Vec<LiveDongle> = Vec::new();
    let mut udp = Vec::new();
    let mut trackers = Vec::new();
    for (i, a) in s.agents().iter().enumerate() {
        let cf = s
            .fleet()
            .get(&a.id)
            .with_context(|| format!("{} is not in the fleet", a.id))?;
        trackers.push(cf.rigid_body.clone());
        let uri: LinkUri = cf
            .link
            .uri()
            .parse()
            .with_context(|| format!("{}: bad URI", a.id))?;
        match uri {
            LinkUri::Radio(r) => {
                let part = match &cf.link {
                    Link::Radio { dongle, .. } => dongle.clone(),
                    Link::Udp { .. } => r.dongle().to_string(),
                };
                let target = Target {
                    channel: r.channel(),
                    rate: r.rate(),
                    address: r.address(),
                };
                let entry = match dongles.iter_mut().position(|d| d.dongle == *r.dongle()) {
                    Some(k) => &mut dongles[k],
                    None => {
                        let kind = s
                            .radio()
                            .dongles
                            .iter()
                            .find(|d| d.dongle == part)
                            .map_or(DongleKind::CrazyradioPa, |d| d.kind);
                        dongles.push(LiveDongle {
                            part,
                            dongle: r.dongle().clone(),
                            kind,
                            agents: Vec::new(),
                            channels: Vec::new(),
                        });
                        let last = dongles.len() - 1;
                        &mut dongles[last]
                    }
                };
                if !entry.channels.contains(&(target.channel, target.rate)) {
                    entry.channels.push((target.channel, target.rate));
                }
                entry.agents.push(RadioAgent { agent: i, target });
            }
            LinkUri::Udp(u) => udp.push((i, u)),
        }
    }
    if matches!(mocap, SourceUri::Replay(_)) && !dongles.is_empty() {
        // Recorded poses say nothing about where a real Crazyflie is now.
        bail!(
            "{}: mocap.source {} plays a recording: real Crazyflies cannot fly on recorded \
             poses (replay:// is for udp:// simulators only)",
            s.file(),
            mocap
        );
    }
    Ok(LivePlan {
        dongles,
        udp,
        // Distinct by validation; for udp:// agents what `sim serve --scenario` gives agent i
        // (address E7E7E7E7<i + 1>).
        packed_ids: s.packed_ids().to_vec(),
        mocap,
        trackers,
    })
}

fn kind_name(k: DongleKind) -> &'static str {
    match k {
        DongleKind::CrazyradioPa => "Crazyradio PA",
        DongleKind::Crazyradio2 => "Crazyradio 2.0",
    }
}

/// What will fly, for the user to confirm.
fn print_plan(s: &Scenario, p: &LivePlan, out: &mut dyn Write) -> anyhow::Result<()> {
    writeln!(out)?;
    writeln!(
        out,
        "LIVE FLIGHT: {} ({}), {} Crazyflies, {:.0} s mission at {:.2} m",
        s.name(),
        s.mode().name(),
        s.agents().len(),
        s.duration_s(),
        s.flight().altitude_m
    )?;
    for a in s.agents() {
        if let Some(cf) = s.fleet().get(&a.id) {
            writeln!(
                out,
                "  {:<8} {:<32} rigid body {:<8} start [{:.2}, {:.2}]",
                a.id,
                cf.link.uri(),
                cf.rigid_body,
                a.start.x,
                a.start.y
            )?;
        }
    }
    for LiveDongle {
        part,
        kind,
        agents,
        channels,
        ..
    } in &p.dongles
    {
        let ch: Vec<String> = channels
            .iter()
            .map(|(c, r)| format!("channel {c} {r}"))
            .collect();
        writeln!(
            out,
            "  dongle {part}: {}, {} Crazyflies, {}",
            kind_name(*kind),
            agents.len(),
            ch.join(", ")
        )?;
    }
    if !p.udp.is_empty() {
        writeln!(out, "  udp: {} Crazyflies (simulator)", p.udp.len())?;
    }
    writeln!(
        out,
        "  mocap: {} (trackers {})",
        p.mocap,
        p.trackers.join(", ")
    )?;
    let scripted = s.timeline().events.len();
    if scripted > 0 {
        writeln!(
            out,
            "  timeline: {scripted} scripted failures are NOT acted out live (the records say when they were due)"
        )?;
    }
    out.flush()?;
    Ok(())
}

/// Ask for confirmation: `yes` typed on a terminal, or `--yes`. Without `--yes`, a stdin that
/// is not a terminal refuses (a script must say so explicitly).
pub(super) fn confirm(
    yes: bool,
    tty: bool,
    input: &mut dyn BufRead,
    prompt: &mut dyn Write,
) -> anyhow::Result<()> {
    if yes {
        return Ok(());
    }
    if !tty {
        bail!(
            "refusing to fly live: stdin is not a terminal, so nobody can confirm; pass --yes \
             to fly from a script"
        );
    }
    write!(
        prompt,
        "Type yes to fly these Crazyflies for real (anything else aborts): "
    )?;
    prompt.flush()?;
    let mut line = String::new();
    input.read_line(&mut line)?;
    if line.trim() == "yes" {
        Ok(())
    } else {
        bail!(
            "not confirmed ({:?} is not \"yes\"): nothing flew",
            line.trim()
        )
    }
}

/// Open the dongle a `radio://` URI names.
fn open(part: &str, d: &Dongle) -> anyhow::Result<Crazyradio<RusbBackend>> {
    let opened = match d {
        Dongle::Index(i) => open_by_index(usize::from(*i)),
        Dongle::Serial(s) => open_by_serial(s),
    };
    let (backend, info) = opened.map_err(|e| match e {
        UsbError::NotFound(why) => anyhow!(
            "no Crazyradio found for dongle {part} ({why}); plug it in and check \
             `streamline radio list`"
        ),
        UsbError::Unavailable(why) => anyhow!(
            "no Crazyradio found for dongle {part}: USB is not available on this machine ({why})"
        ),
        other => anyhow!("cannot open Crazyradio {part}: {other}"),
    })?;
    Crazyradio::new(backend, info).with_context(|| format!("Crazyradio {part}"))
}

/// `fly --live` after the scenario was loaded.
pub(super) fn live(
    req: &FlyRequest,
    s: &Scenario,
    dir: &RunFolder,
    out: &mut dyn Write,
) -> anyhow::Result<Outcome> {
    if !crate::check_cmd::check(&req.scenario, req.planner, out)? {
        bail!(
            "{} must not fly as it stands: `streamline check` refused it (see above); nothing \
             was started",
            req.scenario.display()
        );
    }
    let p = plan(s)?;
    print_plan(s, &p, out)?;
    let stdin = std::io::stdin();
    confirm(
        req.yes,
        std::io::IsTerminal::is_terminal(&stdin),
        &mut stdin.lock(),
        &mut std::io::stderr(),
    )?;

    // Hardware first: a missing dongle fails before anything is written or started.
    let mut radios = Vec::new();
    for d in &p.dongles {
        let (part, r) = (&d.part, open(&d.part, &d.dongle)?);
        writeln!(
            out,
            "dongle {part}: {} firmware {} opened",
            r.kind(),
            r.version()
        )?;
        let said = match d.kind {
            DongleKind::CrazyradioPa => streamline_radio::RadioKind::CrazyradioPa,
            DongleKind::Crazyradio2 => streamline_radio::RadioKind::Crazyradio2,
        };
        if r.kind() != said {
            // The radio budget was computed for the other kind.
            writeln!(
                out,
                "  WARNING: the scenario lists dongle {part} as a {}; `streamline check` \
                 computed its radio budget for that",
                kind_name(d.kind)
            )?;
        }
        radios.push(r);
    }

    let interrupts = watch_interrupts()?;
    let clock = Arc::new(MonotonicClock::new());
    let coarse = Arc::new(clock.with_margin(Duration::ZERO));
    let dyn_clock: Arc<dyn Clock> = coarse.clone();
    let link_config = LinkConfig {
        link_lost_after: Duration::try_from_secs_f64(s.safety().link_loss_s)
            .unwrap_or(Duration::from_millis(500)),
        ..LinkConfig::default()
    };
    let mut flight = Flight::new(
        s,
        FlightOptions {
            planner: req.planner,
            ..FlightOptions::new(p.packed_ids.clone())
        },
    )?;
    flight.profile_planner(Arc::new(MonotonicClock::new()));

    // The mocap client runs on its own runtime thread and publishes into a pose table.
    let mocap_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("streamline-mocap")
        .enable_all()
        .build()
        .context("cannot start the mocap runtime")?;
    let source = {
        let _in_runtime = mocap_rt.enter();
        // A relative replay file is found next to the scenario, as its fleet file is.
        let here = req
            .scenario
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        streamline_mocap::source::source_from(&p.mocap, &p.trackers, dyn_clock.clone(), &|f| {
            std::fs::read(here.join(f))
        })
        .with_context(|| format!("cannot start mocap source {}", p.mocap))?
    };
    let poses = source.table().clone();

    let (records, capture_tx) = Records::create(dir)?;
    let (record_tx, record_rx) = crossbeam_channel::bounded(1 << 14);
    let writer = spawn_writer(s.clone(), records, record_rx)?;
    let mut uplink = ThreadUplink::new(s.agents().len());
    let setup = (|| -> anyhow::Result<()> {
        for (index, (radio, d)) in radios.into_iter().zip(&p.dongles).enumerate() {
            let LiveDongle {
                part,
                kind,
                agents,
                channels,
                ..
            } = d;
            let capture = ChannelCapture::new(capture_tx.clone(), index as u8);
            let thread = RadioThread::spawn_with_capture(
                radio,
                SchedulerConfig::default(),
                dyn_clock.clone(),
                Some(Box::new(capture)),
            )?;
            for a in agents {
                thread
                    .add_link(a.agent as LinkId, a.target, link_config.clone())
                    .map_err(|e| anyhow!("dongle {part}: {e}"))?;
                uplink.route[a.agent] = Some(Route::Radio(index, a.agent as LinkId));
            }
            uplink.rigs.push(ThreadRig {
                name: part.clone(),
                kind: *kind,
                thread,
                channels: channels.clone(),
                stats: BTreeMap::new(),
                counters: DongleCounters::default(),
                meter: RateMeter::default(),
            });
        }
        if !p.udp.is_empty() {
            let capture = ChannelCapture::new(capture_tx.clone(), p.dongles.len() as u8);
            let thread = UdpThread::spawn(dyn_clock.clone(), Some(Box::new(capture)))?;
            for (agent, uri) in &p.udp {
                thread
                    .add_link(*agent as LinkId, uri, link_config.clone())
                    .with_context(|| format!("{}: {uri}", s.agents()[*agent].id))?;
                uplink.route[*agent] = Some(Route::Udp(*agent as LinkId));
            }
            uplink.udp = Some(UdpRig {
                thread,
                stats: BTreeMap::new(),
                counters: DongleCounters::default(),
                meter: RateMeter::default(),
            });
        }
        Ok(())
    })();
    drop(capture_tx);
    if let Err(e) = setup {
        uplink.shutdown();
        drop(record_tx);
        let _ = writer.join();
        return Err(e);
    }

    let t0 = clock.now();
    let mut stats = LoopStats::default();
    let rt = Realtime {
        clock: &clock,
        t0,
        poses: &poses,
        interrupts: &interrupts,
        record_tx: &record_tx,
        fleet: None,
        mocap: None,
    };
    let result = run_loop(s, &mut flight, &mut uplink, &rt, &mut stats);
    let done = finish_realtime(
        s,
        "live",
        "LIVE flight",
        &flight,
        uplink,
        record_tx,
        writer,
        &stats,
        result,
        &interrupts,
        dir,
        out,
    );
    let mocap_status = source.table().status();
    drop(source);
    mocap_rt.shutdown_timeout(Duration::from_secs(1));
    let outcome = done?;
    if outcome == Outcome::Aborted {
        // Nothing took off: say why, with what the mocap client last saw.
        let _ = writeln!(
            std::io::stderr(),
            "the live flight was aborted before its mission (reason in {}); mocap: {mocap_status}",
            dir.join("events.jsonl").display()
        );
    }
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn err(r: anyhow::Result<()>) -> String {
        format!("{:#}", r.unwrap_err())
    }

    #[test]
    fn confirmation_needs_yes_typed_on_a_terminal_or_the_flag() {
        let mut prompt = Vec::new();
        // --yes: nothing read, nothing asked.
        confirm(true, false, &mut &b""[..], &mut prompt).unwrap();
        assert!(prompt.is_empty());
        // A pipe without --yes refuses before reading anything.
        let e = err(confirm(false, false, &mut &b"yes\n"[..], &mut prompt));
        assert!(
            e.contains("stdin is not a terminal") && e.contains("--yes"),
            "{e}"
        );
        // On a terminal only "yes" flies.
        confirm(false, true, &mut &b"yes\n"[..], &mut prompt).unwrap();
        assert!(String::from_utf8_lossy(&prompt).contains("Type yes"));
        for no in ["no\n", "y\n", "YES please\n", ""] {
            let e = err(confirm(false, true, &mut no.as_bytes(), &mut Vec::new()));
            assert!(e.contains("not confirmed"), "{no:?}: {e}");
        }
    }

    fn scenario(fleet: &str, extra: &str) -> Scenario {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let text = std::fs::read_to_string(root.join("scenarios/sncf.toml")).unwrap() + extra;
        let fleet = fleet.to_string();
        let mut resolve = |_: &str| {
            Ok(config::FleetSource {
                name: "fleet.toml".into(),
                text: fleet.clone(),
            })
        };
        config::parse_scenario(&text, "s.toml", &mut resolve).unwrap()
    }

    fn fleet_text() -> String {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        std::fs::read_to_string(root.join("config/fleet.toml")).unwrap()
    }

    #[test]
    fn a_plan_needs_a_mocap_source_and_applies_its_transform() {
        let e = plan(&scenario(&fleet_text(), ""))
            .err()
            .map(|e| e.to_string())
            .unwrap();
        assert!(
            e.contains("no mocap source") && e.contains("[mocap]"),
            "{e}"
        );
        let s = scenario(
            &fleet_text(),
            "\n[mocap]\nsource = \"vrpn://10.1.2.3\"\ntransform = \"y-up\"\n",
        );
        let p = plan(&s).unwrap();
        assert_eq!(p.mocap.to_string(), "vrpn://10.1.2.3:3883?frame=y-up");
        assert_eq!(p.trackers, ["cf1", "cf2", "cf3", "cf4", "cf5", "cf6"]);
        // The shipped fleet: cf1-cf3 on dongle 0, cf4-cf6 on dongle 1, ids from addresses.
        let per: Vec<(&str, usize)> = p
            .dongles
            .iter()
            .map(|d| (d.part.as_str(), d.agents.len()))
            .collect();
        assert_eq!(per, [("0", 3), ("1", 3)]);
        assert_eq!(p.packed_ids, [1, 2, 3, 4, 5, 6]);
        let mut out = Vec::new();
        print_plan(&s, &p, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(text.contains("LIVE FLIGHT"), "{text}");
        assert!(
            text.contains("dongle 0: Crazyradio PA, 3 Crazyflies, channel 80"),
            "{text}"
        );
        assert!(text.contains("NOT acted out"), "{text}");
    }

    #[test]
    fn udp_agents_take_their_scenario_position_as_id_and_clashes_are_refused() {
        let mut fleet = fleet_text();
        for k in 1..=6 {
            fleet = fleet.replace(
                &format!(
                    "radio://{}/{}/2M/E7E7E7E70{k}",
                    (k - 1) / 3,
                    80 + 10 * ((k - 1) / 3)
                ),
                &format!("udp://127.0.0.1:{}", 19850 + k - 1),
            );
        }
        let extra = "\n[mocap]\nsource = \"vrpn://127.0.0.1:3883\"\n";
        let p = plan(&scenario(&fleet, extra)).unwrap();
        assert!(p.dongles.is_empty());
        assert_eq!(p.udp.len(), 6);
        assert_eq!(p.packed_ids, [1, 2, 3, 4, 5, 6]);
        // One UDP agent (id 1 by position) next to radio agents whose addresses end 02..06
        // works; make cf2's address end in 01 and it clashes with cf1. Validation refuses it,
        // so no command (check, dry run, live) gets a scenario that could fly it.
        let mixed = fleet_text()
            .replace("radio://0/80/2M/E7E7E7E701", "udp://127.0.0.1:19850")
            .replace("E7E7E7E702", "E7E7E7E701");
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/sncf.toml"),
        )
        .unwrap()
            + extra;
        let mut resolve = |_: &str| {
            Ok(config::FleetSource {
                name: "fleet.toml".into(),
                text: mixed.clone(),
            })
        };
        let e = config::parse_scenario(&text, "s.toml", &mut resolve)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cf1 and cf2 would share packed external-pose id 1"),
            "{e}"
        );
    }

    #[test]
    fn recorded_poses_never_fly_real_crazyflies() {
        let replay = "\n[mocap]\nsource = \"replay://session.slmocap\"\n";
        let e = plan(&scenario(&fleet_text(), replay))
            .err()
            .map(|e| e.to_string())
            .unwrap();
        assert!(e.contains("cannot fly on recorded poses"), "{e}");
        // Simulated Crazyflies over UDP may.
        let mut fleet = fleet_text();
        for k in 1..=6 {
            fleet = fleet.replace(
                &format!(
                    "radio://{}/{}/2M/E7E7E7E70{k}",
                    (k - 1) / 3,
                    80 + 10 * ((k - 1) / 3)
                ),
                &format!("udp://127.0.0.1:{}", 19850 + k - 1),
            );
        }
        assert!(plan(&scenario(&fleet, replay)).is_ok());
    }
}
