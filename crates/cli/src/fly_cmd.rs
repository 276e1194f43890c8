//! `streamline fly`: wires the station's control loop to the radio and the simulator, and
//! writes the run's records (format: docs/records.md).
//!
//! `--fast` is one thread on virtual time: each 10 ms the simulated fleet is advanced, the
//! simulated mocap publishes into a [`PoseTable`], the loop ticks, and every dongle's
//! [`RadioScheduler`] (over an [`EmulatedDongle`] with its real transfer times, on its own
//! virtual clock so that dongles work in parallel as real ones do) is stepped up to the next
//! tick. Nothing depends on the wall clock, so a scenario and seed give byte-identical
//! records.
//!
//! The real-time dry run and `--live` share one loop ([`run_loop`]) over one radio thread per
//! dongle (and a UDP thread for `udp://` Crazyflies); they differ in what is on the other side:
//! emulated dongles with the simulated fleet and mocap, or real dongles, UDP links and the
//! scenario's mocap source (`fly_live.rs`).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, bail};
use serde_json::{Value, json};
use streamline_core::{
    BodyPose, Clock, NamedPose, PoseFrame, PoseSource, PoseTable, Quaternion, Timestamp, Vec3,
    VirtualClock,
};
use streamline_crtp::Command as _;
use streamline_crtp::hl::HlCommand;
use streamline_crtp::link::{LinkConfig, LinkEvent, LinkStats};
use streamline_crtp::pcap::{PcapRecord, PcapWriter};
use streamline_crtp::setpoint::NotifySetpointsStop;
use streamline_radio::{
    Air, ChannelCapture, Crazyradio, DataRate, DongleCounters, EmulatedConfig, EmulatedDongle,
    LinkId, LinkUri, MonotonicClock, Personality, RadioEvent, RadioScheduler, RadioThread,
    RadioThreadError, SchedulerConfig, ShutdownReport, Target, ThreadEvent, UdpThread, UsbBackend,
};
use streamline_sim::fault::{Fault, FaultAction};
use streamline_sim::fleet::lock;
use streamline_sim::mocap::BodyConfig;
use streamline_sim::{AgentConfig, MocapConfig, SharedAgent, SimCrazyflie, SimMocap};
use streamline_station::config::{self, DongleKind, FailureKind, Link, Scenario};
use streamline_station::flight::{
    Ending, EventKind, Flight, FlightEvent, FlightOptions, FlightPhase, FlightSummary,
    PlannerProfile, Row, TickOutput,
};
use streamline_station::rehearse::{Closest, PlannerChoice};
use streamline_station::uplink::{AgentIndex, Uplink, UplinkError, UplinkEvent};

/// What the user asked for.
#[derive(Debug, Clone)]
pub struct FlyRequest {
    /// Scenario file.
    pub scenario: PathBuf,
    /// Virtual time, as fast as possible.
    pub fast: bool,
    /// Real Crazyflies (dongles, UDP links) and the scenario's mocap source.
    pub live: bool,
    /// Live: fly without asking for confirmation (scripts).
    pub yes: bool,
    /// Planner override.
    pub planner: PlannerChoice,
    /// Run folder.
    pub out: Option<PathBuf>,
    /// Dry runs: fly even when `streamline check` refuses the scenario.
    pub force: bool,
    /// Clear the run folder first when it holds a previous run.
    pub overwrite: bool,
}

#[path = "fly_live.rs"]
mod live;
#[path = "fly_records.rs"]
mod records;
use records::{RecordMsg, Records, RunFolder, spawn_writer};

/// How a `fly` run ended; its exit status is [`Outcome::exit_code`] (docs/user-guide.md,
/// "Signals and exit codes"). A run that could not start or failed on an error exits 1 instead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The mission was flown and everyone landed (agents that failed were handled): exit 0.
    Completed,
    /// Stopped before the mission (connect timeout, parameters, mocap, pre-flight checks),
    /// not by the operator: exit 3.
    Aborted,
    /// A first stop signal: everyone landed in place, or nothing had taken off: exit 4.
    Interrupted,
    /// A second stop signal: the emergency stop was sent, motors off: exit 5.
    EmergencyStop,
    /// Every agent that flew was declared failed: exit 6.
    AllFailed,
    /// The run went past its time limit (connection, take-off, mission, landing, plus 30 s);
    /// whoever was airborne was landed in place: exit 7.
    TimeLimit,
}

impl Outcome {
    fn of(sum: &FlightSummary, time_limit: bool) -> Outcome {
        match sum.ending {
            Ending::EmergencyStop => Outcome::EmergencyStop,
            // At the limit the loop lands everyone as an interrupt does.
            _ if time_limit => Outcome::TimeLimit,
            Ending::Interrupted => Outcome::Interrupted,
            Ending::Aborted => Outcome::Aborted,
            Ending::AllFailed => Outcome::AllFailed,
            Ending::Completed => Outcome::Completed,
        }
    }

    /// The process's exit status for this outcome.
    pub fn exit_code(self) -> u8 {
        match self {
            Outcome::Completed => 0,
            Outcome::Aborted => 3,
            Outcome::Interrupted => 4,
            Outcome::EmergencyStop => 5,
            Outcome::AllFailed => 6,
            Outcome::TimeLimit => 7,
        }
    }

    /// Name for summary.json's `ending`.
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Completed => "completed",
            Outcome::Aborted => "aborted",
            Outcome::Interrupted => "interrupted",
            Outcome::EmergencyStop => "emergency_stop",
            Outcome::AllFailed => "all_failed",
            Outcome::TimeLimit => "time_limit",
        }
    }

    /// What to tell the user when the exit status is not 0.
    pub fn message(self) -> Option<&'static str> {
        Some(match self {
            Outcome::Completed => return None,
            Outcome::Aborted => {
                "the flight was aborted before its mission (reason in events.jsonl)"
            }
            Outcome::Interrupted => "the flight was interrupted: everyone landed in place",
            Outcome::EmergencyStop => "the flight ended with an emergency stop: motors off",
            Outcome::AllFailed => "every Crazyflie that flew was declared failed",
            Outcome::TimeLimit => "the run exceeded its time limit",
        })
    }
}

/// Loop period.
const TICK: Duration = Duration::from_millis(10);

/// One dongle: its scheduler, its own virtual clock, the channels its Crazyflies use.
struct DongleRig<B: UsbBackend> {
    name: String,
    kind: DongleKind,
    sched: RadioScheduler<B>,
    clock: Arc<VirtualClock>,
    channels: Vec<(u8, DataRate)>,
    raw: Vec<RadioEvent>,
    stats: BTreeMap<LinkId, LinkStats>,
    counters: DongleCounters,
}

/// Turn a radio event into what the loop sees; keep statistics for the summary.
fn radio_event(
    e: RadioEvent,
    events: &mut Vec<UplinkEvent>,
    stats: &mut BTreeMap<LinkId, LinkStats>,
    counters: &mut DongleCounters,
) {
    match e {
        RadioEvent::Link { id, event } => {
            let agent = id as usize;
            match event {
                LinkEvent::Connected { .. } => events.push(UplinkEvent::Connected { agent }),
                LinkEvent::Lost {
                    since, detected_at, ..
                } => events.push(UplinkEvent::Lost {
                    agent,
                    silent_s: detected_at.saturating_since(since).as_secs_f64(),
                }),
                LinkEvent::Recovered { .. } => events.push(UplinkEvent::Recovered { agent }),
                LinkEvent::SafelinkEnabled | LinkEvent::SafelinkFallback { .. } => {}
            }
        }
        RadioEvent::Downlink { id, packet, .. } => events.push(UplinkEvent::Downlink {
            agent: id as usize,
            packet,
        }),
        RadioEvent::TransferError { id, error, .. } => events.push(UplinkEvent::Trouble {
            agent: id.map(|i| i as usize),
            message: error,
        }),
        RadioEvent::Stats { id, stats: st, .. } => {
            events.push(UplinkEvent::Quality {
                agent: id as usize,
                ack_rate: st.ack_rate,
            });
            if let Some(l) = st.latency {
                events.push(UplinkEvent::Latency {
                    agent: id as usize,
                    mean_s: l.mean.as_secs_f64(),
                });
            }
            stats.insert(id, *st);
        }
        RadioEvent::Dongle { counters: c, .. } => *counters = c,
    }
}

/// The [`Uplink`] over one [`RadioScheduler`] per dongle, stepped by the harness.
struct SchedulerUplink<B: UsbBackend> {
    dongles: Vec<DongleRig<B>>,
    /// Agent index to (dongle, link id).
    route: Vec<Option<(usize, LinkId)>>,
    events: Vec<UplinkEvent>,
}

impl<B: UsbBackend> SchedulerUplink<B> {
    fn link(&self, agent: AgentIndex) -> Result<(usize, LinkId), UplinkError> {
        self.route
            .get(agent)
            .copied()
            .flatten()
            .ok_or(UplinkError::UnknownAgent(agent))
    }

    /// Step every dongle's scheduler on its own clock up to `until`.
    fn run_until(&mut self, until: Timestamp) -> anyhow::Result<()> {
        for d in &mut self.dongles {
            while d.clock.now() < until {
                let wake = d.sched.step(&*d.clock, &mut d.raw)?;
                if wake > d.clock.now() {
                    d.clock.advance_to(wake.min(until));
                }
            }
            for e in d.raw.drain(..) {
                radio_event(e, &mut self.events, &mut d.stats, &mut d.counters);
            }
        }
        Ok(())
    }
}

impl<B: UsbBackend> Uplink for SchedulerUplink<B> {
    fn set_setpoint(
        &mut self,
        agent: AgentIndex,
        packet: streamline_crtp::Packet,
    ) -> Result<(), UplinkError> {
        let (d, id) = self.link(agent)?;
        self.dongles[d]
            .sched
            .set_setpoint(id, packet)
            .map_err(|e| UplinkError::Stopped(e.to_string()))
    }

    fn queue(
        &mut self,
        agent: AgentIndex,
        packet: streamline_crtp::Packet,
    ) -> Result<(), UplinkError> {
        let (d, id) = self.link(agent)?;
        self.dongles[d]
            .sched
            .queue(id, packet)
            .map_err(|_| UplinkError::QueueFull(agent))
    }

    fn broadcast(&mut self, packets: &[streamline_crtp::Packet], repeats: u8) {
        for d in &mut self.dongles {
            for &(channel, rate) in &d.channels {
                d.sched.broadcast(channel, rate, packets.to_vec(), repeats);
            }
        }
    }

    fn drain_events(&mut self, out: &mut Vec<UplinkEvent>) {
        out.append(&mut self.events);
    }
}

/// The simulated Crazyflies of a dry run, one per scenario agent.
#[derive(Clone)]
struct SimFleet {
    agents: Vec<SharedAgent>,
    /// Critical battery voltage of each agent's type, volts.
    critical_v: Vec<f64>,
}

impl SimFleet {
    fn advance_to(&self, t: Timestamp) {
        for a in &self.agents {
            lock(a).advance_to(t);
        }
    }

    /// Act out a scripted failure. Hover and land: the Crazyflie's own failsafe takes over
    /// (as a failed onboard component would leave it) and it stops answering the station, so
    /// the station learns of it by losing the link. Radio silence: silent, the commander's
    /// watchdog runs. Crash: motors off.
    fn inject(&self, agent: usize, kind: FailureKind) {
        let Some(a) = self.agents.get(agent) else {
            return;
        };
        let mut cf = lock(a);
        let stop = NotifySetpointsStop {
            remain_valid_ms: 100,
        }
        .encode();
        match kind {
            FailureKind::Hover => {
                let p = cf.body().pos;
                cf.handle_crtp(&stop, false);
                let hold = HlCommand::go_to(
                    [p[0] as f32, p[1] as f32, p[2] as f32],
                    0.0,
                    1.0,
                    false,
                    false,
                    0,
                    12,
                );
                cf.handle_crtp(&hold.encode(), false);
                cf.apply_fault(FaultAction::Inject(Fault::RadioSilence));
            }
            FailureKind::Land => {
                cf.handle_crtp(&stop, false);
                cf.handle_crtp(&HlCommand::land(0.0, 2.0, 0, None).encode(), false);
                cf.apply_fault(FaultAction::Inject(Fault::RadioSilence));
            }
            FailureKind::RadioSilence => cf.apply_fault(FaultAction::Inject(Fault::RadioSilence)),
            FailureKind::Crash => cf.apply_fault(FaultAction::Inject(Fault::Crash)),
            FailureKind::BatteryCritical => {
                // A sag that puts the loaded cell 0.1 V under its type's critical voltage.
                let critical = self.critical_v.get(agent).copied().unwrap_or(3.7);
                let volts = (cf.vbat() - critical + 0.1).max(0.1);
                cf.apply_fault(FaultAction::Inject(Fault::BatterySag { volts }));
            }
            // The harness hides the body from the simulated mocap (see `Dropouts`).
            FailureKind::MocapDropout => {}
        }
    }
}

/// Bodies hidden from the simulated mocap by scripted dropouts, and when they come back.
#[derive(Default)]
struct Dropouts {
    /// (body, end; `None`: to the end of the run)
    hidden: Vec<(String, Option<Timestamp>)>,
}

impl Dropouts {
    /// Hide the bodies of the dropouts due now; show again those whose time is up.
    fn update(
        &mut self,
        s: &Scenario,
        flight: &Flight,
        inject: &[(AgentIndex, FailureKind)],
        now: Timestamp,
        mocap: &mut SimMocap,
    ) {
        for &(agent, kind) in inject {
            if kind != FailureKind::MocapDropout {
                continue;
            }
            let Some(body) = flight.bodies().get(agent) else {
                continue;
            };
            let duration = s
                .timeline()
                .events
                .iter()
                .find(|e| e.agent == agent && e.kind == FailureKind::MocapDropout)
                .and_then(|e| e.duration_s)
                .and_then(|d| Duration::try_from_secs_f64(d).ok());
            mocap.set_occluded(body, true);
            self.hidden
                .push((body.clone(), duration.map(|d| now.saturating_add(d))));
        }
        self.hidden.retain(|(body, end)| match end {
            Some(end) if *end <= now => {
                mocap.set_occluded(body, false);
                false
            }
            _ => true,
        });
    }
}

fn failure_name(k: FailureKind) -> &'static str {
    match k {
        FailureKind::Hover => "hover",
        FailureKind::Land => "land",
        FailureKind::RadioSilence => "radio_silence",
        FailureKind::Crash => "crash",
        FailureKind::BatteryCritical => "battery_critical",
        FailureKind::MocapDropout => "mocap_dropout",
    }
}

/// Target of each agent and its dongle name, from the fleet file's URIs.
fn targets(s: &Scenario) -> anyhow::Result<Vec<(Target, String)>> {
    s.agents()
        .iter()
        .map(|a| {
            let cf = s
                .fleet()
                .get(&a.id)
                .with_context(|| format!("{} is not in the fleet", a.id))?;
            let dongle = match &cf.link {
                Link::Radio { dongle, .. } => dongle.clone(),
                Link::Udp { uri } => bail!(
                    "{}: {uri}: dry runs fly radio Crazyflies only (udp:// is for `sim serve`)",
                    a.id
                ),
            };
            let uri: LinkUri = cf
                .link
                .uri()
                .parse()
                .with_context(|| format!("{}: bad URI", a.id))?;
            let LinkUri::Radio(r) = uri else {
                bail!("{}: not a radio URI", a.id);
            };
            Ok((
                Target {
                    channel: r.channel(),
                    rate: r.rate(),
                    address: r.address(),
                },
                dongle,
            ))
        })
        .collect()
}

fn kind_static(k: &str) -> &'static str {
    match k {
        "phase" => "phase",
        "connected" => "connected",
        "link_lost" => "link_lost",
        "link_recovered" => "link_recovered",
        "failure_scripted" => "failure_scripted",
        "failure_detected" => "failure_detected",
        "told" => "told",
        "replan" => "replan",
        "goal_reached" => "goal_reached",
        "safety_hold" => "safety_hold",
        "warning" => "warning",
        "aborted" => "aborted",
        "interrupted" => "interrupted",
        "emergency_stop" => "emergency_stop",
        "toc" => "toc",
        "param_set" => "param_set",
        "param_failed" => "param_failed",
        "battery_log" => "battery_log",
        "mocap_ready" => "mocap_ready",
        "battery" => "battery",
        "missing" => "missing",
        "disconnected" => "disconnected",
        "record_error" => "record_error",
        _ => "other",
    }
}

fn certificate_json(c: &streamline_flow::Certificate) -> Value {
    json!({
        "agents": c.agents,
        "r_min0_m": finite(c.r_min0),
        "zeta_max": finite(c.zeta_max),
        "d_min_bound_m": finite(c.d_min_bound),
        "required_m": c.required,
        "passed": c.passed,
    })
}

/// JSON has no infinity: an infinite bound (fewer than two agents) is written as null.
fn finite(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

fn event_json(s: &Scenario, e: &FlightEvent) -> Value {
    let mut v = json!({ "t_s": e.t_s });
    if let Some(i) = e.agent {
        v["agent"] = json!(s.agents().get(i).map_or("?", |a| a.id.as_str()));
    }
    let (kind, details): (&str, Value) = match &e.kind {
        EventKind::Phase(p) => ("phase", json!({ "phase": p.name() })),
        EventKind::Connected => ("connected", json!({})),
        EventKind::LinkLost { silent_s } => ("link_lost", json!({ "silent_s": silent_s })),
        EventKind::LinkRecovered => ("link_recovered", json!({})),
        EventKind::FailureScripted { kind, mission_t_s } => (
            "failure_scripted",
            json!({ "failure": failure_name(*kind), "mission_t_s": mission_t_s }),
        ),
        EventKind::FailureDetected {
            reason,
            position,
            mission_t_s,
        } => {
            let mut d = json!({
                "reason": reason.name(),
                "position_m": position,
                "mission_t_s": mission_t_s,
            });
            match reason {
                streamline_station::flight::FailureReason::PoseStale { age_s } => {
                    d["pose_age_s"] = finite(*age_s)
                }
                streamline_station::flight::FailureReason::TrackingError { error_m } => {
                    d["error_m"] = json!(error_m)
                }
                streamline_station::flight::FailureReason::BatteryCritical { vbat_v }
                | streamline_station::flight::FailureReason::BatteryWarning { vbat_v } => {
                    d["vbat_v"] = finite(*vbat_v)
                }
                streamline_station::flight::FailureReason::LinkLost => {}
            }
            ("failure_detected", d)
        }
        EventKind::Told { action } => (
            "told",
            json!({ "action": match action {
                config::OnFailure::Hover => "hover",
                config::OnFailure::Land => "land",
            } }),
        ),
        EventKind::Replan { team, certificate } => (
            "replan",
            json!({ "team": team, "certificate": certificate_json(certificate) }),
        ),
        EventKind::GoalReached { mission_t_s } => {
            ("goal_reached", json!({ "mission_t_s": mission_t_s }))
        }
        EventKind::LayerOn {
            change_mps,
            infeasible,
        } => (
            "layer_on",
            json!({ "change_mps": change_mps, "infeasible": infeasible }),
        ),
        EventKind::LayerOff => ("layer_off", json!({})),
        EventKind::SafetyHold { reason } => ("safety_hold", json!({ "reason": reason })),
        EventKind::Warning { message } => ("warning", json!({ "message": message })),
        EventKind::Aborted { reason } => ("aborted", json!({ "reason": reason })),
        EventKind::Interrupted => ("interrupted", json!({})),
        EventKind::EmergencyStop => ("emergency_stop", json!({})),
        EventKind::Toc {
            subsystem,
            count,
            from_cache,
        } => (
            "toc",
            json!({ "subsystem": subsystem, "count": count, "from_cache": from_cache }),
        ),
        EventKind::ParamSet { name, value } => {
            ("param_set", json!({ "param": name, "value": value }))
        }
        EventKind::ParamFailed { name, reason } => {
            ("param_failed", json!({ "param": name, "reason": reason }))
        }
        EventKind::BatteryLog { period_ms } => ("battery_log", json!({ "period_ms": period_ms })),
        EventKind::MocapReady { rate_hz } => ("mocap_ready", json!({ "rate_hz": rate_hz })),
        EventKind::Missing { after_s } => ("missing", json!({ "after_s": after_s })),
        EventKind::Battery {
            level,
            vbat_v,
            threshold_v,
        } => (
            "battery",
            json!({ "level": level.name(), "vbat_v": vbat_v, "threshold_v": threshold_v }),
        ),
    };
    v["kind"] = json!(kind);
    if let (Value::Object(m), Value::Object(d)) = (&mut v, details) {
        m.extend(d);
    }
    v
}

fn closest_json(c: &Option<Closest>) -> Value {
    match c {
        Some(c) => json!({ "distance_m": c.distance_m, "t_s": c.t_s, "agents": [c.a, c.b] }),
        None => Value::Null,
    }
}

#[derive(Default)]
struct LoopStats {
    ticks: u64,
    overruns: u64,
    lateness_us: Vec<u64>,
    /// The loop stopped at the run's time limit.
    time_limit: bool,
}

/// Latest time a run may end: connection, take-off, mission and landing, with 30 s of margin.
fn run_limit(s: &Scenario, t0: Timestamp) -> anyhow::Result<Timestamp> {
    let f = s.flight();
    Ok(t0.saturating_add(Duration::try_from_secs_f64(
        s.duration_s() + f.takeoff_duration_s + f.landing_duration_s + 30.0,
    )?))
}

fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted.get(i).copied().unwrap_or(0)
}

fn radio_json(
    name: &str,
    kind: DongleKind,
    c: DongleCounters,
    stats: &BTreeMap<LinkId, LinkStats>,
    duration_s: f64,
) -> Value {
    let per_s = |n: u64| {
        if duration_s > 0.0 {
            n as f64 / duration_s
        } else {
            0.0
        }
    };
    let retries: Vec<f64> = stats.values().filter_map(|s| s.retries_mean).collect();
    let retries_mean = if retries.is_empty() {
        Value::Null
    } else {
        json!(retries.iter().sum::<f64>() / retries.len() as f64)
    };
    json!({
        "dongle": name,
        "kind": match kind { DongleKind::CrazyradioPa => "crazyradio_pa", DongleKind::Crazyradio2 => "crazyradio_2" },
        "packets_per_s": per_s(c.unicast + c.broadcast),
        "unicast_per_s": per_s(c.unicast),
        "broadcast_per_s": per_s(c.broadcast),
        "ack_rate": if c.unicast > 0 { json!(c.acked as f64 / c.unicast as f64) } else { Value::Null },
        "retries_mean": retries_mean,
        "setpoints": c.setpoints,
        "setpoints_dropped": c.setpoints_dropped,
        "polls": c.polls,
        "usb_errors": c.usb_errors,
        "late_ticks": c.late_ticks,
    })
}

fn summary_json(
    s: &Scenario,
    mode: &str,
    sum: &FlightSummary,
    loop_stats: &LoopStats,
    radio: Vec<Value>,
    event_counts: &BTreeMap<&'static str, u64>,
) -> Value {
    let mut late = loop_stats.lateness_us.clone();
    late.sort_unstable();
    json!({
        "scenario": s.name(),
        "mode": s.mode().name(),
        "run": mode,
        "planner": sum.planner,
        "seed": s.simulation().seed,
        "duration_s": sum.duration_s,
        "mission_start_s": sum.mission_start_s,
        "mission_s": sum.mission_s,
        "aborted": sum.aborted,
        "ending": Outcome::of(sum, loop_stats.time_limit).name(),
        "exit_code": Outcome::of(sum, loop_stats.time_limit).exit_code(),
        "signals": [],
        "separation_bound_m": sum.required_m,
        "min_separation_m": {
            "cooperative": closest_json(&sum.cooperative),
            "cross_team": closest_json(&sum.cross_team),
            "to_singular": closest_json(&sum.to_singular),
        },
        "safety_layer": sum.safety_layer.as_ref().map(|l| json!({
            "ticks": l.ticks,
            "ticks_active": l.ticks_active,
            "ticks_infeasible": l.ticks_infeasible,
            "agents_affected": l.agents_affected,
            "largest_change_mps": l.largest_change_mps,
        })),
        "certificate": sum.replans.iter().map(|r| json!({
            "t_s": r.t_s, "team": r.team, "certificate": certificate_json(&r.certificate),
        })).collect::<Vec<_>>(),
        "goals_reached": sum.goals.iter().map(|(id, t)| json!({ "agent": id, "t_s": t })).collect::<Vec<_>>(),
        "goals_reached_count": sum.goals.iter().filter(|(_, t)| t.is_some()).count(),
        "healthy_goals": healthy_goals_json(sum),
        "failures": sum.failures.iter().map(|(id, t, why)| json!({ "agent": id, "t_s": t, "reason": why })).collect::<Vec<_>>(),
        "missing": sum.missing,
        "max_tracking_error_m": sum.max_tracking_error.as_ref().map(|m| json!({
            "error_m": m.error_m, "t_s": m.t_s, "agent": m.agent,
        })),
        "safety_holds": sum.safety_holds,
        "planner_warnings": sum.warnings,
        "events": event_counts,
        "loop": {
            "ticks": loop_stats.ticks,
            "overruns": loop_stats.overruns,
            "lateness_us": {
                "p50": percentile(&late, 0.5),
                "p99": percentile(&late, 0.99),
                "max": late.last().copied().unwrap_or(0),
            },
        },
        "radio": radio,
    })
}

/// Run `streamline fly`; how the flight ended gives the exit status.
pub fn fly(req: &FlyRequest, out: &mut dyn Write) -> anyhow::Result<Outcome> {
    fly_with(req, true, out)
}

/// One run of `streamline sweep`: `fly --fast --force --out dir` on this thread, with the same
/// records, but no warning on the terminal when `check` refuses the scenario (the verdict is
/// in `summary.json`) and no plots (`streamline plot DIR` draws them).
pub fn fly_sweep_run(
    scenario: &Path,
    dir: &Path,
    planner: PlannerChoice,
    out: &mut dyn Write,
) -> anyhow::Result<Outcome> {
    let req = FlyRequest {
        scenario: scenario.to_path_buf(),
        fast: true,
        live: false,
        yes: false,
        planner,
        out: Some(dir.to_path_buf()),
        force: true,
        overwrite: false,
    };
    fly_with(&req, false, out)
}

/// [`fly`]; `terminal` false for a sweep's runs (see [`fly_sweep_run`]).
fn fly_with(req: &FlyRequest, terminal: bool, out: &mut dyn Write) -> anyhow::Result<Outcome> {
    let s = crate::load_scenario(&req.scenario)?;
    // A fast run is named by its seed (it is reproducible); a real-time one by when it started.
    let dir = req.out.clone().unwrap_or_else(|| {
        let started = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or_else(|_| "now".to_string(), |d| d.as_secs().to_string());
        let tag = if req.fast {
            format!("seed{}", s.simulation().seed)
        } else if req.live {
            format!("live-{started}")
        } else {
            started
        };
        PathBuf::from("runs").join(format!("{}-{tag}", s.name()))
    });
    if req.live && req.fast {
        bail!("--live flies in real time: drop --fast");
    }
    if req.live && req.force {
        bail!("--force is for dry runs: a live flight flies only what `streamline check` lets fly");
    }
    let clear = records::vet_folder(&dir, req.overwrite)?;
    // Live flight runs the check itself, and never flies past a refusal.
    let check = if req.live {
        json!({ "verdict": "may_fly", "forced": false })
    } else {
        check_gate(req, terminal, out)?
    };
    let read = |p: &Path| std::fs::read(p).with_context(|| format!("cannot read {}", p.display()));
    // An inline fleet is named after the scenario itself.
    let fleet_text = if s.fleet().file() != s.file() {
        Some(read(Path::new(s.fleet().file()))?)
    } else {
        None
    };
    let run = RunFolder {
        base: json!({
            "scenario": s.name(),
            "mode": s.mode().name(),
            "run": if req.live { "live" } else if req.fast { "fast" } else { "realtime" },
            "planner": streamline_station::rehearse::planner_name(&s, req.planner),
            "seed": s.simulation().seed,
            "check": check,
        }),
        dir,
        clear,
        scenario_text: read(&req.scenario)?,
        fleet_text,
        durable: !req.fast,
        short: Arc::default(),
    };
    let flown = if req.live {
        live::live(req, &s, &run, out)
    } else if req.fast {
        fast(&s, req.planner, &run, out)
    } else {
        realtime(&s, req.planner, &run, out)
    };
    // The log is closed whether the run succeeded or not, so that it holds the reason.
    let log = crate::logging::close_run_log();
    let outcome = flown?;
    let mut short = run.short.lock().unwrap_or_else(|e| e.into_inner()).clone();
    if let Some((error, lost_bytes)) = log {
        short.retain(|f| f.file != "station.log");
        short.push(records::ShortFile {
            file: "station.log".into(),
            error,
            t_s: None,
            lost_bytes,
            lost: 0,
            unit: "lines",
        });
    }
    if !short.is_empty() {
        let lines: Vec<String> = short
            .iter()
            .map(|f| format!("  {}", f.describe()))
            .collect();
        bail!(
            "the flight went on to its end, but its records in {} are short (no plots drawn):\n{}",
            run.display(),
            lines.join("\n")
        );
    }
    if terminal {
        crate::plot_cmd::plot(&run, out)?;
    }
    Ok(outcome)
}

/// A dry run's gate: `streamline check`. A scenario it lets fly flies; one it refuses flies
/// only with `--force`, with its reasons shown first. Returns `summary.json`'s `check` key.
fn check_gate(req: &FlyRequest, terminal: bool, out: &mut dyn Write) -> anyhow::Result<Value> {
    let mut report = Vec::new();
    if crate::check_cmd::check(&req.scenario, req.planner, &mut report)? {
        writeln!(out, "check: may fly")?;
        return Ok(json!({ "verdict": "may_fly", "forced": false }));
    }
    out.write_all(&report)?;
    out.flush()?;
    let reasons = check_reasons(&String::from_utf8_lossy(&report));
    if !req.force {
        bail!(
            "{} must not fly as it stands: `streamline check` refused it ({}; report above); \
             nothing flew. --force flies the dry run anyway",
            req.scenario.display(),
            reasons.join("; ")
        );
    }
    if terminal {
        eprintln!(
            "WARNING: `streamline check` refused {} ({}); flying the dry run anyway (--force)",
            req.scenario.display(),
            reasons.join("; ")
        );
    }
    Ok(json!({ "verdict": "must_not_fly", "forced": true, "reasons": reasons }))
}

/// The lines of a refusing `check` report that say why: those its findings flag in capitals
/// (`INVALID`, `OVER BUDGET`, `BELOW BOUND`, `NOT REACHED`, `FAIL`, ...) and a rehearsal that
/// could not run. Capitals that flag nothing (a certificate's `PASS`, names) are not reasons.
fn check_reasons(report: &str) -> Vec<String> {
    const NOT_FLAGS: [&str; 9] = [
        "PASS", "SOLE", "SNCF", "TVNC", "ORCA", "VRPN", "TOML", "CRTP", "NATNET",
    ];
    let flag = |w: &str| {
        w.len() >= 3 && w.chars().all(|c| c.is_ascii_uppercase()) && !NOT_FLAGS.contains(&w)
    };
    let flagged = |l: &str| {
        l.starts_with("rehearsal failed")
            || l.starts_with("rehearsal: not available")
            || l.split(|c: char| !c.is_ascii_alphabetic()).any(flag)
    };
    let reasons: Vec<String> = report
        .lines()
        .filter(|l| !l.starts_with("verdict:") && flagged(l))
        .map(|l| l.trim().to_string())
        .collect();
    if reasons.is_empty() {
        vec!["verdict: MUST NOT FLY".to_string()]
    } else {
        reasons
    }
}

/// One dongle of a dry run, before its scheduler exists.
struct DonglePlan {
    index: usize,
    name: String,
    kind: DongleKind,
    emulated: EmulatedConfig,
    /// (agent, where it listens)
    links: Vec<(AgentIndex, Target)>,
    channels: Vec<(u8, DataRate)>,
}

/// Everything of a dry run but the radio: the simulated Crazyflies on the air, the simulated
/// mocap, the pose table it feeds and the loop.
struct World {
    air: Air,
    fleet: SimFleet,
    mocap: SimMocap,
    poses: PoseTable,
    flight: Flight,
    dongles: Vec<DonglePlan>,
    link_config: LinkConfig,
}

fn world(s: &Scenario, planner: PlannerChoice, t0: Timestamp) -> anyhow::Result<World> {
    let sim = *s.simulation();
    let targets = targets(s)?;

    // The simulated Crazyflies, each at its scenario start, on the ground.
    let air = Air::new();
    let mut agents = Vec::new();
    for (k, (a, (target, _))) in s.agents().iter().zip(&targets).enumerate() {
        let cfg = AgentConfig {
            address: target.address,
            start_pos: [a.start.x, a.start.y, 0.0],
            seed: sim.seed.wrapping_mul(1000).wrapping_add(k as u64),
            ..AgentConfig::default()
        };
        let agent: SharedAgent = Arc::new(Mutex::new(SimCrazyflie::new(cfg, t0)));
        air.add_peer(*target, agent.clone());
        agents.push(agent);
    }
    let critical_v = s
        .agents()
        .iter()
        .map(|a| {
            s.fleet()
                .get(&a.id)
                .and_then(|c| s.fleet().type_of(c))
                .map_or(3.7, |t| t.battery_critical_v)
        })
        .collect();
    let fleet = SimFleet { agents, critical_v };

    // The simulated mocap, publishing into the table the loop reads.
    let mut mocap = SimMocap::new(
        MocapConfig {
            rate_hz: sim.mocap_rate_hz,
            // Validation bounds it to [0, 0.1] s; never a silent 0 if that ever changes.
            latency: Duration::try_from_secs_f64(sim.mocap_latency_s)
                .context("simulation.mocap_latency_s is not a duration")?,
            seed: sim.seed,
            body: BodyConfig {
                noise_m: sim.mocap_noise_m,
                dropout: sim.mocap_dropout_ratio,
                ..BodyConfig::default()
            },
        },
        t0,
    );
    let mut flight = Flight::new(
        s,
        FlightOptions {
            planner,
            ..FlightOptions::new(targets.iter().map(|(t, _)| t.address.0[4]).collect())
        },
    )?;
    // Planner cost for the terminal summary (wall clock; never in the records).
    flight.profile_planner(Arc::new(MonotonicClock::new()));
    for (body, agent) in flight.bodies().iter().zip(&fleet.agents) {
        mocap.add_body(body, agent.clone());
    }
    let poses = PoseTable::new();
    poses.set_status("simulated mocap");

    let link_config = LinkConfig {
        link_lost_after: Duration::try_from_secs_f64(s.safety().link_loss_s)
            .unwrap_or(Duration::from_millis(500)),
        ..LinkConfig::default()
    };
    // Dongles in order of first use.
    let mut names: Vec<String> = Vec::new();
    for (_, d) in &targets {
        if !names.contains(d) {
            names.push(d.clone());
        }
    }
    let dongles = names
        .into_iter()
        .enumerate()
        .map(|(index, name)| {
            let kind = s
                .radio()
                .dongles
                .iter()
                .find(|d| d.dongle == name)
                .map_or(DongleKind::CrazyradioPa, |d| d.kind);
            let links: Vec<(AgentIndex, Target)> = targets
                .iter()
                .enumerate()
                .filter(|(_, (_, dn))| *dn == name)
                .map(|(i, (t, _))| (i, *t))
                .collect();
            let mut channels = Vec::new();
            for (_, t) in &links {
                if !channels.contains(&(t.channel, t.rate)) {
                    channels.push((t.channel, t.rate));
                }
            }
            DonglePlan {
                index,
                emulated: EmulatedConfig {
                    personality: match kind {
                        DongleKind::CrazyradioPa => Personality::PA,
                        DongleKind::Crazyradio2 => Personality::CR2,
                    },
                    packet_loss: sim.packet_loss_ratio,
                    ack_loss: sim.ack_loss_ratio,
                    seed: sim.seed.wrapping_add(index as u64 + 1),
                    record_transfers: false,
                    serial: format!("EMULATED{index}"),
                    ..EmulatedConfig::default()
                },
                name,
                kind,
                links,
                channels,
            }
        })
        .collect();
    Ok(World {
        air,
        fleet,
        mocap,
        poses,
        flight,
        dongles,
        link_config,
    })
}

fn fast(
    s: &Scenario,
    planner: PlannerChoice,
    dir: &RunFolder,
    out: &mut dyn Write,
) -> anyhow::Result<Outcome> {
    let t0 = Timestamp::ZERO;
    let World {
        air,
        fleet,
        mut mocap,
        poses,
        mut flight,
        dongles,
        link_config,
    } = world(s, planner, t0)?;

    // One scheduler per dongle, each on its own virtual clock.
    let (mut records, capture_tx) = Records::create(dir)?;
    let mut uplink = SchedulerUplink {
        dongles: Vec::new(),
        route: vec![None; s.agents().len()],
        events: Vec::new(),
    };
    for d in dongles {
        let clock = Arc::new(VirtualClock::starting_at(t0));
        let dongle = EmulatedDongle::new(d.emulated, clock.clone(), air.clone());
        let info = dongle.device_info();
        let radio = Crazyradio::new(dongle, info)?;
        let mut sched = RadioScheduler::new(radio, SchedulerConfig::default(), clock.now());
        sched.set_capture(Box::new(ChannelCapture::new(
            capture_tx.clone(),
            d.index as u8,
        )));
        for (i, target) in &d.links {
            sched.add_link(*i as LinkId, *target, link_config.clone(), clock.now())?;
            uplink.route[*i] = Some((d.index, *i as LinkId));
        }
        uplink.dongles.push(DongleRig {
            name: d.name,
            kind: d.kind,
            sched,
            clock,
            channels: d.channels,
            raw: Vec::new(),
            stats: BTreeMap::new(),
            counters: DongleCounters::default(),
        });
    }
    drop(capture_tx);

    let mut t = t0;
    let mut stats = LoopStats::default();
    let limit = run_limit(s, t0)?;
    let mut dropouts = Dropouts::default();
    loop {
        fleet.advance_to(t);
        for frame in mocap.poll(t) {
            poses.publish(pose_frame(&frame));
        }
        let tick: TickOutput = flight.tick(t, &mut uplink, &poses);
        stats.ticks += 1;
        stats.lateness_us.push(0);
        for &(agent, kind) in &tick.inject {
            fleet.inject(agent, kind);
        }
        dropouts.update(s, &flight, &tick.inject, t, &mut mocap);
        records.rows(s, &tick.rows)?;
        records.events(s, &tick.events)?;
        records.drain_capture()?;
        records.at(t.as_secs_f64());
        if tick.done {
            break;
        }
        if t >= limit {
            records.extra_event(json!({
                "t_s": t.as_secs_f64(), "kind": "aborted",
                "reason": "the run exceeded its time limit",
            }))?;
            stats.time_limit = true;
            break;
        }
        uplink.run_until(t + TICK)?;
        t += TICK;
    }
    let summary = flight.summary();
    // The emulated links are dropped with the harness: nothing more goes on the air.
    records.extra_event(disconnect_event(
        &summary,
        uplink.route.iter().flatten().count(),
    ))?;
    let radio: Vec<Value> = uplink
        .dongles
        .iter()
        .map(|d| {
            radio_json(
                &d.name,
                d.kind,
                d.sched.counters(),
                &d.stats,
                summary.duration_s,
            )
        })
        .collect();
    let sum = summary_json(s, "fast", &summary, &stats, radio, &records.event_counts);
    records.finish(sum)?;
    print_summary(
        out,
        "dry run on virtual time",
        s,
        &summary,
        flight.planner_profile(),
        dir,
    )?;
    Ok(Outcome::of(&summary, stats.time_limit))
}

fn pose_frame(f: &streamline_sim::MocapFrame) -> PoseFrame {
    let mocap_time_s = f.captured.as_secs_f64();
    PoseFrame {
        received: f.available,
        frame: Some(f.number),
        mocap_time_s,
        bodies: f
            .bodies
            .iter()
            .map(|b| {
                let [x, y, z] = b.position;
                let [qx, qy, qz, qw] = b.orientation;
                let mut pose = BodyPose::tracked(
                    Vec3::new(x, y, z),
                    Quaternion::new(qx, qy, qz, qw),
                    f.available,
                );
                pose.mocap_time_s = mocap_time_s;
                pose.frame = Some(f.number);
                NamedPose {
                    name: b.name.clone(),
                    sensor: 0,
                    pose,
                }
            })
            .collect(),
    }
}

fn print_summary(
    out: &mut dyn Write,
    how: &str,
    s: &Scenario,
    sum: &FlightSummary,
    profile: Option<PlannerProfile>,
    dir: &Path,
) -> anyhow::Result<()> {
    writeln!(
        out,
        "{} ({}, planner {}): {how}, {:.1} s",
        s.name(),
        s.mode().name(),
        sum.planner,
        sum.duration_s
    )?;
    let line = |c: &Option<Closest>| {
        c.as_ref().map_or_else(
            || "-".to_string(),
            |c| {
                format!(
                    "{:.3} m ({} / {} at {:.2} s)",
                    c.distance_m, c.a, c.b, c.t_s
                )
            },
        )
    };
    writeln!(
        out,
        "  closest cooperative   {}   (bound {:.3} m)",
        line(&sum.cooperative),
        sum.required_m
    )?;
    if sum.cross_team.is_some() {
        writeln!(out, "  closest other team    {}", line(&sum.cross_team))?;
    }
    if let Some(c) = &sum.to_singular {
        writeln!(
            out,
            "  closest to a failure  {}",
            crate::check_cmd::exclusion_margin(
                c,
                streamline_station::rehearse::exclusion_radius(s.mode())
            )
        )?;
    }
    if let Some(l) = &sum.safety_layer {
        writeln!(
            out,
            "  separation layer      {} (mission)",
            crate::check_cmd::layer_activity(l)
        )?;
    }
    for (id, t, why) in &sum.failures {
        writeln!(out, "  failed                {id} at {t:.2} s ({why})")?;
    }
    for id in &sum.missing {
        writeln!(
            out,
            "  missing               {id} (never connected; left on the ground)"
        )?;
    }
    let reached = sum.goals.iter().filter(|(_, t)| t.is_some()).count();
    let (healthy_reached, healthy) = healthy_goals(sum);
    let failed = sum.goals.len() - healthy;
    if failed == 0 {
        writeln!(
            out,
            "  goals reached         {reached} of {}",
            sum.goals.len()
        )?;
    } else {
        writeln!(
            out,
            "  goals reached         {healthy_reached} of {healthy} agents that stayed healthy \
             ({reached} of {} cooperative; {failed} failed)",
            sum.goals.len()
        )?;
    }
    writeln!(out, "  replans               {}", sum.replans.len())?;
    if let Some(p) = profile.filter(|p| p.ticks > 0) {
        writeln!(
            out,
            "  planner cost          {:.1} us per tick (max {:.1} us, {} ticks; wall clock)",
            1e6 * p.busy_s / p.ticks as f64,
            1e6 * p.max_s,
            p.ticks
        )?;
    }
    if sum.aborted {
        writeln!(out, "  ABORTED before the mission")?;
    }
    writeln!(out, "records in {}", dir.display())?;
    Ok(())
}

/// Packets per second and the fraction acked, between the last two counter reports of one
/// radio thread (they come once per statistics window, so this is a rate over the last
/// window, not a spike of one tick).
#[derive(Debug, Clone, Copy, Default)]
struct RateMeter {
    last: Option<(Timestamp, DongleCounters)>,
    pps: f64,
    ack: Option<f64>,
}

impl RateMeter {
    /// `per_poll`: acks answer polls only (UDP echoes), not every packet.
    fn update(&mut self, at: Timestamp, c: DongleCounters, per_poll: bool) {
        if let Some((t, p)) = self.last {
            let dt = at.saturating_since(t).as_secs_f64();
            if dt > 0.0 {
                let sent = |c: &DongleCounters| c.unicast + c.broadcast;
                self.pps = sent(&c).saturating_sub(sent(&p)) as f64 / dt;
                let asked = if per_poll {
                    c.polls.saturating_sub(p.polls)
                } else {
                    c.unicast.saturating_sub(p.unicast)
                };
                let acked = c.acked.saturating_sub(p.acked);
                self.ack = (asked > 0).then(|| (acked.min(asked)) as f64 / asked as f64);
            }
        }
        self.last = Some((at, c));
    }
}

/// One dongle of a real-time run: its radio thread and what it reported.
struct ThreadRig {
    name: String,
    kind: DongleKind,
    thread: RadioThread,
    channels: Vec<(u8, DataRate)>,
    stats: BTreeMap<LinkId, LinkStats>,
    counters: DongleCounters,
    meter: RateMeter,
}

/// The UDP Crazyflies of a live run (simulators served over UDP), all on one thread.
struct UdpRig {
    thread: UdpThread,
    stats: BTreeMap<LinkId, LinkStats>,
    counters: DongleCounters,
    meter: RateMeter,
}

/// Where an agent's packets go.
#[derive(Debug, Clone, Copy)]
enum Route {
    /// Dongle (index into the rigs) and link id.
    Radio(usize, LinkId),
    /// A UDP link of the UDP thread.
    Udp(LinkId),
}

/// The [`Uplink`] over one [`RadioThread`] per dongle, plus the UDP thread (real time).
struct ThreadUplink {
    rigs: Vec<ThreadRig>,
    udp: Option<UdpRig>,
    route: Vec<Option<Route>>,
    events: Vec<UplinkEvent>,
}

impl ThreadUplink {
    fn new(agents: usize) -> ThreadUplink {
        ThreadUplink {
            rigs: Vec::new(),
            udp: None,
            route: vec![None; agents],
            events: Vec::new(),
        }
    }

    fn link(&self, agent: AgentIndex) -> Result<Route, UplinkError> {
        self.route
            .get(agent)
            .copied()
            .flatten()
            .ok_or(UplinkError::UnknownAgent(agent))
    }

    /// Packets per second over every radio thread, and the fraction acked.
    fn rates(&self) -> (f64, Option<f64>) {
        let meters: Vec<&RateMeter> = self
            .rigs
            .iter()
            .map(|r| &r.meter)
            .chain(self.udp.iter().map(|u| &u.meter))
            .collect();
        let pps = meters.iter().map(|m| m.pps).sum();
        let acks: Vec<f64> = meters.iter().filter_map(|m| m.ack).collect();
        let ack = (!acks.is_empty()).then(|| acks.iter().sum::<f64>() / acks.len() as f64);
        (pps, ack)
    }

    /// Stop every thread (which closes the capture channel), all at once so that each
    /// dongle's last traffic goes out in parallel; each thread's report, by name.
    fn shutdown(&mut self) -> Vec<(String, ShutdownReport)> {
        let rigs: Vec<ThreadRig> = self.rigs.drain(..).collect();
        let udp = self.udp.take();
        std::thread::scope(|scope| {
            let radios: Vec<_> = rigs
                .into_iter()
                .map(|r| {
                    let name = format!("dongle {}", r.name);
                    (name, scope.spawn(move || r.thread.shutdown()))
                })
                .collect();
            let udp = udp.map(|u| ("udp".to_string(), scope.spawn(move || u.thread.shutdown())));
            radios
                .into_iter()
                .chain(udp)
                .map(|(name, h)| {
                    let report = h.join().unwrap_or_else(|_| ShutdownReport {
                        failure: Some("its shutdown panicked".into()),
                        ..ShutdownReport::default()
                    });
                    (name, report)
                })
                .collect()
        })
    }
}

fn thread_error(agent: AgentIndex, e: RadioThreadError) -> UplinkError {
    match e {
        RadioThreadError::Busy => UplinkError::QueueFull(agent),
        RadioThreadError::Stopped => UplinkError::Stopped("radio thread stopped".into()),
    }
}

/// What one radio (or UDP) thread reported, turned into the loop's events.
#[allow(clippy::too_many_arguments)]
fn thread_events(
    name: &str,
    rx: &crossbeam_channel::Receiver<ThreadEvent>,
    events: &mut Vec<UplinkEvent>,
    stats: &mut BTreeMap<LinkId, LinkStats>,
    counters: &mut DongleCounters,
    meter: &mut RateMeter,
    per_poll: bool,
) {
    while let Ok(ev) = rx.try_recv() {
        match ev {
            ThreadEvent::Radio(e) => {
                if let RadioEvent::Dongle { at, counters: c } = &e {
                    meter.update(*at, *c, per_poll);
                }
                radio_event(e, events, stats, counters)
            }
            ThreadEvent::Refused(e) => events.push(UplinkEvent::Trouble {
                agent: None,
                message: format!("{name}: {e}"),
            }),
            ThreadEvent::Stopped(why) => events.push(UplinkEvent::Trouble {
                agent: None,
                message: format!(
                    "{name}: radio thread stopped{}",
                    why.map(|w| format!(": {w}")).unwrap_or_default()
                ),
            }),
        }
    }
}

impl Uplink for ThreadUplink {
    fn set_setpoint(
        &mut self,
        agent: AgentIndex,
        packet: streamline_crtp::Packet,
    ) -> Result<(), UplinkError> {
        match self.link(agent)? {
            Route::Radio(d, id) => match self.rigs.get(d) {
                Some(r) => r.thread.set_setpoint(id, packet),
                None => return Err(UplinkError::UnknownAgent(agent)),
            },
            Route::Udp(id) => match &self.udp {
                Some(u) => u.thread.set_setpoint(id, packet),
                None => return Err(UplinkError::UnknownAgent(agent)),
            },
        }
        Ok(())
    }

    fn queue(
        &mut self,
        agent: AgentIndex,
        packet: streamline_crtp::Packet,
    ) -> Result<(), UplinkError> {
        let r = match self.link(agent)? {
            Route::Radio(d, id) => self.rigs.get(d).map(|r| r.thread.queue(id, packet)),
            Route::Udp(id) => self.udp.as_ref().map(|u| u.thread.queue(id, packet)),
        };
        r.ok_or(UplinkError::UnknownAgent(agent))?
            .map_err(|e| thread_error(agent, e))
    }

    fn broadcast(&mut self, packets: &[streamline_crtp::Packet], repeats: u8) {
        for r in &mut self.rigs {
            for &(channel, rate) in &r.channels {
                if let Err(e) = r.thread.broadcast(channel, rate, packets.to_vec(), repeats) {
                    self.events.push(UplinkEvent::Trouble {
                        agent: None,
                        message: format!("dongle {}: broadcast refused: {e}", r.name),
                    });
                }
            }
        }
        if let Some(u) = &self.udp {
            // UDP has no broadcast: the thread sends it to every Crazyflie.
            if let Err(e) = u.thread.broadcast(packets.to_vec(), repeats) {
                self.events.push(UplinkEvent::Trouble {
                    agent: None,
                    message: format!("udp: broadcast refused: {e}"),
                });
            }
        }
    }

    fn drain_events(&mut self, out: &mut Vec<UplinkEvent>) {
        for r in &mut self.rigs {
            let name = format!("dongle {}", r.name);
            thread_events(
                &name,
                r.thread.events(),
                &mut self.events,
                &mut r.stats,
                &mut r.counters,
                &mut r.meter,
                false,
            );
        }
        if let Some(u) = &mut self.udp {
            thread_events(
                "udp",
                u.thread.events(),
                &mut self.events,
                &mut u.stats,
                &mut u.counters,
                &mut u.meter,
                true,
            );
        }
        out.append(&mut self.events);
    }
}

/// The stop signals a real-time flight counts, once the handler is installed: each one is a
/// Ctrl-C (the first lands everyone, the second is the emergency stop).
struct Interrupts {
    count: AtomicU32,
    names: Mutex<Vec<&'static str>>,
}

impl Interrupts {
    /// The name of stop signal `i` (0 the first).
    fn name(&self, i: u32) -> &'static str {
        let names = self.names.lock().unwrap_or_else(|e| e.into_inner());
        names.get(i as usize).copied().unwrap_or("signal")
    }

    fn names(&self) -> Vec<&'static str> {
        self.names.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    fn record(&self, name: &'static str) {
        self.names
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(name);
        self.count.fetch_add(1, Ordering::SeqCst);
    }
}

/// What the `n`th stop signal (0 the first) does in `phase`, for the terminal.
fn interrupt_text(n: u32, phase: FlightPhase) -> &'static str {
    if n >= 1 {
        return "EMERGENCY STOP: motors off";
    }
    match phase {
        FlightPhase::Connecting | FlightPhase::Params | FlightPhase::MocapWait => {
            "stopping before take-off: nothing flies"
        }
        FlightPhase::TakingOff | FlightPhase::Mission => {
            "landing everyone where they are (Ctrl-C, SIGTERM, SIGHUP or SIGQUIT again: \
             emergency stop)"
        }
        FlightPhase::Landing | FlightPhase::Done => {
            "already landing (Ctrl-C, SIGTERM, SIGHUP or SIGQUIT again: emergency stop)"
        }
    }
}

/// Count SIGINT (Ctrl-C), SIGTERM, SIGHUP (a closed terminal or SSH session) and SIGQUIT
/// from now on: none of them kills the process any more, the loop lands or stops everyone.
fn watch_interrupts() -> anyhow::Result<Arc<Interrupts>> {
    use tokio::signal::unix::{SignalKind, signal};
    let interrupts = Arc::new(Interrupts {
        count: AtomicU32::new(0),
        names: Mutex::new(Vec::new()),
    });
    let c = interrupts.clone();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    // Register the handlers before flying, so that an early signal is not fatal.
    let (ready_tx, ready_rx) = crossbeam_channel::bounded::<std::io::Result<()>>(1);
    std::thread::Builder::new()
        .name("streamline-signal".into())
        .spawn(move || {
            rt.block_on(async move {
                let kinds = [
                    SignalKind::interrupt(),
                    SignalKind::terminate(),
                    SignalKind::hangup(),
                    SignalKind::quit(),
                ];
                let mut sigs = Vec::new();
                for k in kinds {
                    match signal(k) {
                        Ok(s) => sigs.push(s),
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                            return;
                        }
                    }
                }
                let _ = ready_tx.send(Ok(()));
                let [int, term, hup, quit] = &mut sigs[..] else {
                    return;
                };
                loop {
                    let name = tokio::select! {
                        Some(()) = int.recv() => "SIGINT",
                        Some(()) = term.recv() => "SIGTERM",
                        Some(()) = hup.recv() => "SIGHUP",
                        Some(()) = quit.recv() => "SIGQUIT",
                        else => return,
                    };
                    c.record(name);
                }
            })
        })?;
    match ready_rx.recv_timeout(Duration::from_secs(2)) {
        Ok(Ok(())) => Ok(interrupts),
        Ok(Err(e)) => Err(anyhow::anyhow!(
            "cannot handle the stop signals (Ctrl-C, SIGTERM, SIGHUP, SIGQUIT): {e}; nothing flew"
        )),
        Err(_) => bail!("the signal handler did not start within 2 s; nothing flew"),
    }
}

/// The status line: refreshed 4 times a second in place on a terminal, one line every 5 s
/// when stderr is a pipe or a file (a log gets a trace, not a flood).
struct StatusLine {
    tty: bool,
    next: Timestamp,
}

impl StatusLine {
    fn new(t0: Timestamp) -> StatusLine {
        StatusLine {
            tty: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            next: t0,
        }
    }

    fn period(&self) -> Duration {
        if self.tty {
            Duration::from_millis(250)
        } else {
            Duration::from_secs(5)
        }
    }

    /// Write `text` to `err` if it is time to; a failed write to stderr is not worth
    /// stopping a flight for.
    fn show(&mut self, now: Timestamp, text: &str, err: &mut dyn Write) {
        if now < self.next {
            return;
        }
        self.next = now + self.period();
        let _ = if self.tty {
            // Clear to the end of the line: the new text may be shorter.
            write!(err, "\r{text}\x1b[K")
        } else {
            writeln!(err, "{text}")
        };
        let _ = err.flush();
    }

    fn end(&self, err: &mut dyn Write) {
        if self.tty {
            let _ = writeln!(err);
        }
    }
}

/// One status line: time, phase, agents ok and failed, closest approach, radio and mocap
/// rates (the slowest body's).
fn status_text(
    run_s: f64,
    flight: &Flight,
    agents: usize,
    uplink: &ThreadUplink,
    poses: &PoseTable,
    now: Timestamp,
) -> String {
    let sum = flight.summary();
    let failed = sum.failures.len();
    let closest = sum
        .cooperative
        .as_ref()
        .map_or_else(|| "-".to_string(), |c| format!("{:.2} m", c.distance_m));
    let (pps, ack) = uplink.rates();
    let ack = ack.map_or_else(|| "-".to_string(), |a| format!("{:.0} %", 100.0 * a));
    let mocap = flight
        .bodies()
        .iter()
        .map(|b| poses.stats(b, now).map_or(0.0, |st| st.rate_hz))
        .fold(f64::INFINITY, f64::min);
    let mocap = if mocap.is_finite() {
        format!("{mocap:.0} Hz")
    } else {
        "-".to_string()
    };
    format!(
        "t {run_s:6.1} s  {:<10} agents {} ok {failed} failed  closest {closest}  radio {pps:.0} pkt/s ack {ack}  mocap {mocap}",
        flight.phase().name(),
        agents.saturating_sub(failed),
    )
}

/// What the real-time loop works with besides the flight and the uplink.
struct Realtime<'a> {
    clock: &'a MonotonicClock,
    t0: Timestamp,
    poses: &'a PoseTable,
    interrupts: &'a Interrupts,
    record_tx: &'a crossbeam_channel::Sender<RecordMsg>,
    /// The simulated fleet that acts out scripted failures (dry run); live, nothing does.
    fleet: Option<&'a SimFleet>,
    /// The simulated mocap that acts out scripted dropouts (dry run); live, nothing does.
    mocap: Option<&'a Mutex<SimMocap>>,
}

/// The loop at 100 Hz on this thread (deadline sleep, then a short spin) until the flight is
/// done or over its time limit. Returns the records dropped because the writer lagged.
fn run_loop(
    s: &Scenario,
    flight: &mut Flight,
    uplink: &mut ThreadUplink,
    rt: &Realtime<'_>,
    stats: &mut LoopStats,
) -> (anyhow::Result<()>, u64) {
    let mut records_dropped = 0u64;
    let mut dropouts = Dropouts::default();
    let mut status = StatusLine::new(rt.t0);
    let mut handled = 0;
    // Interrupts the loop made itself (at the time limit), which a signal then follows.
    let mut forced = 0;
    let mut deadline = rt.clock.now();
    let result = (|| -> anyhow::Result<()> {
        let mut limit = run_limit(s, rt.t0)?;
        loop {
            rt.clock.sleep_until(deadline);
            let now = rt.clock.now();
            stats
                .lateness_us
                .push(now.saturating_since(deadline).as_micros() as u64);
            let pressed = rt.interrupts.count.load(Ordering::SeqCst);
            while handled < pressed {
                let name = rt.interrupts.name(handled);
                let _ = writeln!(
                    std::io::stderr(),
                    "{}{name}: {}",
                    if status.tty { "\n" } else { "" },
                    interrupt_text(handled + forced, flight.phase())
                );
                flight.interrupt();
                handled += 1;
            }
            let tick = flight.tick(now, uplink, rt.poses);
            stats.ticks += 1;
            if let Some(fleet) = rt.fleet {
                for &(agent, kind) in &tick.inject {
                    fleet.inject(agent, kind);
                }
            }
            if let Some(mocap) = rt.mocap {
                let mut mocap = mocap.lock().unwrap_or_else(|e| e.into_inner());
                dropouts.update(s, flight, &tick.inject, now, &mut mocap);
            }
            let done = tick.done;
            if rt
                .record_tx
                .try_send(RecordMsg::Tick(tick.rows, tick.events))
                .is_err()
            {
                records_dropped += 1;
            }
            if now >= status.next {
                let run_s = now.saturating_since(rt.t0).as_secs_f64();
                let text = status_text(run_s, flight, s.agents().len(), uplink, rt.poses, now);
                status.show(now, &text, &mut std::io::stderr());
            }
            if done {
                return Ok(());
            }
            if now >= limit {
                if stats.time_limit {
                    // The landing ordered at the limit did not finish either.
                    return Ok(());
                }
                stats.time_limit = true;
                let airborne = matches!(
                    flight.phase(),
                    FlightPhase::TakingOff | FlightPhase::Mission | FlightPhase::Landing
                );
                let _ = rt.record_tx.send(RecordMsg::Extra(json!({
                    "t_s": now.saturating_since(rt.t0).as_secs_f64(), "kind": "aborted",
                    "reason": if airborne {
                        "the run exceeded its time limit: everyone lands where they are"
                    } else {
                        "the run exceeded its time limit"
                    },
                })));
                if !airborne {
                    return Ok(());
                }
                // Never leave a Crazyflie in the air without setpoints: land as at a first
                // stop signal (a signal from now on is the emergency stop), then end.
                if flight.phase() != FlightPhase::Landing {
                    flight.interrupt();
                    forced += 1;
                }
                limit = now.saturating_add(
                    Duration::try_from_secs_f64(s.flight().landing_duration_s + 5.0)
                        .unwrap_or(Duration::from_secs(10)),
                );
            }
            deadline += TICK;
            if rt.clock.now() > deadline {
                // The tick ran past the next deadline: count it, skip the missed ones.
                stats.overruns += 1;
                while deadline < rt.clock.now() {
                    deadline += TICK;
                }
            }
        }
    })();
    status.end(&mut std::io::stderr());
    (result, records_dropped)
}

/// After a real-time run: last reports, stop the radio threads, let the writer finish, write
/// summary.json and print the summary with the run folder.
#[allow(clippy::too_many_arguments)]
fn finish_realtime(
    s: &Scenario,
    run: &str,
    how: &str,
    flight: &Flight,
    mut uplink: ThreadUplink,
    record_tx: crossbeam_channel::Sender<RecordMsg>,
    writer: std::thread::JoinHandle<anyhow::Result<Records>>,
    stats: &LoopStats,
    loop_result: (anyhow::Result<()>, u64),
    signals: &Interrupts,
    dir: &Path,
    out: &mut dyn Write,
) -> anyhow::Result<Outcome> {
    let (result, records_dropped) = loop_result;
    let mut last = Vec::new();
    uplink.drain_events(&mut last);
    let summary = flight.summary();
    let mut radio: Vec<Value> = uplink
        .rigs
        .iter()
        .map(|r| radio_json(&r.name, r.kind, r.counters, &r.stats, summary.duration_s))
        .collect();
    if let Some(u) = &uplink.udp {
        radio.push(udp_json(u.counters, &u.stats, summary.duration_s));
    }
    let links = uplink.route.iter().flatten().count();
    // Every thread puts what the last ticks queued (an emergency stop, a land) on the air
    // before it lets its dongle go; what could not be sent is a warning.
    for (name, report) in uplink.shutdown() {
        if report.is_clean() {
            continue;
        }
        let message = format!("{name}: at shutdown: {}", unsent_text(s, &summary, &report));
        let _ = writeln!(std::io::stderr(), "WARNING: {message}");
        let _ = record_tx.send(RecordMsg::Extra(json!({
            "t_s": finite(summary.duration_s), "kind": "warning", "message": message,
        })));
    }
    let _ = record_tx.send(RecordMsg::Extra(disconnect_event(&summary, links)));
    // The radio threads are gone, so the capture is complete; let the writer finish.
    drop(record_tx);
    let records = writer
        .join()
        .map_err(|_| anyhow::anyhow!("the record writer panicked"))??;
    result?;
    let mut sum = summary_json(s, run, &summary, stats, radio, &records.event_counts);
    sum["loop"]["records_dropped"] = json!(records_dropped);
    sum["signals"] = json!(signals.names());
    records.finish(sum)?;
    print_summary(out, how, s, &summary, flight.planner_profile(), dir)?;
    let mut late = stats.lateness_us.clone();
    late.sort_unstable();
    writeln!(
        out,
        "  loop                  {} ticks, {} overruns, lateness p50 {} us, p99 {} us",
        stats.ticks,
        stats.overruns,
        percentile(&late, 0.5),
        percentile(&late, 0.99)
    )?;
    Ok(Outcome::of(&summary, stats.time_limit))
}

/// What a thread's shutdown report says could not be sent, naming the Crazyflies (and saying
/// which of them had been declared failed: a silent one cannot acknowledge).
fn unsent_text(s: &Scenario, sum: &FlightSummary, r: &ShutdownReport) -> String {
    let mut parts = Vec::new();
    if r.broadcasts_unsent > 0 {
        parts.push(format!(
            "{} broadcast packets were never put on the air",
            r.broadcasts_unsent
        ));
    }
    if !r.reliable_unsent.is_empty() {
        let ids: Vec<String> = r
            .reliable_unsent
            .iter()
            .map(|(id, n)| {
                let who = s.agents().get(*id as usize).map_or("?", |a| a.id.as_str());
                match sum.failures.iter().find(|(f, _, _)| f == who) {
                    Some((_, t, why)) => format!("{who} ({n}; failed at {t:.1} s, {why})"),
                    None => format!("{who} ({n})"),
                }
            })
            .collect();
        parts.push(format!(
            "queued packets never acknowledged by {}",
            ids.join(", ")
        ));
    }
    if let Some(why) = &r.failure {
        parts.push(why.clone());
    }
    parts.join("; ")
}

/// The last event of a run: the links closed (radio threads stopped, UDP sockets closed), at
/// the run's end.
fn disconnect_event(summary: &FlightSummary, links: usize) -> Value {
    json!({ "t_s": finite(summary.duration_s), "kind": "disconnected", "links": links })
}

/// The UDP thread's entry in summary.json's `radio` list: datagrams rather than radio
/// packets, echoes of polls rather than acks.
fn udp_json(c: DongleCounters, stats: &BTreeMap<LinkId, LinkStats>, duration_s: f64) -> Value {
    let per_s = |n: u64| {
        if duration_s > 0.0 {
            n as f64 / duration_s
        } else {
            0.0
        }
    };
    json!({
        "dongle": "udp",
        "kind": "udp",
        "links": stats.len(),
        "packets_per_s": per_s(c.unicast),
        "unicast_per_s": per_s(c.unicast - c.broadcast.min(c.unicast)),
        "broadcast_per_s": per_s(c.broadcast),
        "ack_rate": if c.polls > 0 { json!(c.acked.min(c.polls) as f64 / c.polls as f64) } else { Value::Null },
        "setpoints": c.setpoints,
        "polls": c.polls,
        "send_errors": c.usb_errors,
    })
}

/// The dry run in real time: one radio thread per dongle over an emulated dongle that spends
/// real transfer times, the simulated fleet and mocap stepped on their own thread every
/// millisecond, and the loop on this thread at 100 Hz (deadline sleep, then a short spin).
fn realtime(
    s: &Scenario,
    planner: PlannerChoice,
    dir: &RunFolder,
    out: &mut dyn Write,
) -> anyhow::Result<Outcome> {
    let interrupts = watch_interrupts()?;
    let clock = Arc::new(MonotonicClock::new());
    // Only the loop spins before its deadlines; the dongles and the simulator sleep coarsely
    // on the same time line, so that on a small machine they leave the loop a core.
    let coarse = Arc::new(clock.with_margin(Duration::ZERO));
    let dyn_clock: Arc<dyn Clock> = coarse.clone();
    let t0 = clock.now();
    let World {
        air,
        fleet,
        mocap,
        poses,
        mut flight,
        dongles,
        link_config,
    } = world(s, planner, t0)?;
    let mocap = Arc::new(Mutex::new(mocap));
    let (records, capture_tx) = Records::create(dir)?;
    let (record_tx, record_rx) = crossbeam_channel::bounded(1 << 14);
    let writer = spawn_writer(s.clone(), records, record_rx)?;
    let mut uplink = ThreadUplink::new(s.agents().len());
    for d in dongles {
        let dongle = EmulatedDongle::new(d.emulated, dyn_clock.clone(), air.clone());
        let info = dongle.device_info();
        let radio = Crazyradio::new(dongle, info)?;
        let capture = ChannelCapture::new(capture_tx.clone(), d.index as u8);
        let thread = RadioThread::spawn_with_capture(
            radio,
            SchedulerConfig::default(),
            dyn_clock.clone(),
            Some(Box::new(capture)),
        )?;
        for (i, target) in &d.links {
            thread
                .add_link(*i as LinkId, *target, link_config.clone())
                .map_err(|e| anyhow::anyhow!("dongle {}: {e}", d.name))?;
            uplink.route[*i] = Some(Route::Radio(d.index, *i as LinkId));
        }
        uplink.rigs.push(ThreadRig {
            name: d.name,
            kind: d.kind,
            thread,
            channels: d.channels,
            stats: BTreeMap::new(),
            counters: DongleCounters::default(),
            meter: RateMeter::default(),
        });
    }
    drop(capture_tx);

    // The simulated world runs on its own thread, as the real one would.
    let stop = Arc::new(AtomicBool::new(false));
    let sim_thread = {
        let (stop, clock, fleet, poses, mocap) = (
            stop.clone(),
            coarse.clone(),
            fleet.clone(),
            poses.clone(),
            mocap.clone(),
        );
        std::thread::Builder::new()
            .name("streamline-sim".into())
            .spawn(move || {
                let mut next = clock.now();
                while !stop.load(Ordering::Relaxed) {
                    let now = clock.now();
                    fleet.advance_to(now);
                    let frames = mocap.lock().unwrap_or_else(|e| e.into_inner()).poll(now);
                    for frame in frames {
                        poses.publish(pose_frame(&frame));
                    }
                    next += Duration::from_millis(1);
                    if next < clock.now() {
                        next = clock.now();
                    }
                    clock.sleep_until(next);
                }
            })?
    };

    let mut stats = LoopStats::default();
    let rt = Realtime {
        clock: &clock,
        t0,
        poses: &poses,
        interrupts: &interrupts,
        record_tx: &record_tx,
        fleet: Some(&fleet),
        mocap: Some(&mocap),
    };
    let result = run_loop(s, &mut flight, &mut uplink, &rt, &mut stats);
    stop.store(true, Ordering::Relaxed);
    let _ = sim_thread.join();
    finish_realtime(
        s,
        "realtime",
        "dry run in real time",
        &flight,
        uplink,
        record_tx,
        writer,
        &stats,
        result,
        &interrupts,
        dir,
        out,
    )
}

/// Goals reached by the cooperative agents that were never declared failed, and how many
/// such agents there are: a failed agent's goal is not expected.
fn healthy_goals(sum: &FlightSummary) -> (usize, usize) {
    let healthy: Vec<&Option<f64>> = sum
        .goals
        .iter()
        .filter(|(id, _)| !sum.failures.iter().any(|(f, _, _)| f == id))
        .map(|(_, t)| t)
        .collect();
    (
        healthy.iter().filter(|t| t.is_some()).count(),
        healthy.len(),
    )
}

fn healthy_goals_json(sum: &FlightSummary) -> Value {
    let (reached, of) = healthy_goals(sum);
    json!({ "reached": reached, "of": of, "all": reached == of })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_reasons_are_the_flagged_lines_of_the_report() {
        let report = "s.toml: scenario \"sncf\", mode sncf, 6 agents in 1 teams, 13 s
configuration: valid
  dongle 0    3 agents: setpoints 300 = 900 of 1000 (90 %) ok
  dongle 1    3 agents: setpoints 300 = 1100 of 1000 (110 %) OVER BUDGET
  t =   0.00 s  team healthy: Theorem 1 PASS: 6 agents, r_min0 = 0.6000 m
  t =   2.00 s  team healthy: Theorem 1 FAIL: 5 agents
  SOLE channel 0: 12 multigrid cycles
  goals: NOT REACHED by cf1, cf2
verdict: MUST NOT FLY (see above)
";
        assert_eq!(
            check_reasons(report),
            [
                "dongle 1    3 agents: setpoints 300 = 1100 of 1000 (110 %) OVER BUDGET",
                "t =   2.00 s  team healthy: Theorem 1 FAIL: 5 agents",
                "goals: NOT REACHED by cf1, cf2",
            ]
        );
        assert_eq!(
            check_reasons("rehearsal failed: no planner\nverdict: MUST NOT FLY\n"),
            ["rehearsal failed: no planner"]
        );
        assert_eq!(
            check_reasons("verdict: MUST NOT FLY\n"),
            ["verdict: MUST NOT FLY"]
        );
    }

    #[test]
    fn status_line_refreshes_in_place_on_a_terminal_and_sparsely_in_a_log() {
        let t = |ms: u64| Timestamp::from_millis(ms);
        let mut tty = StatusLine {
            tty: true,
            next: t(0),
        };
        let mut out = Vec::new();
        for ms in (0..=1000).step_by(10) {
            tty.show(t(ms), "x", &mut out);
        }
        tty.end(&mut out);
        let text = String::from_utf8(out).unwrap();
        // 4 Hz: at 0, 250, 500, 750 and 1000 ms, each overwriting the last, one newline at the end.
        assert_eq!(text.matches('\r').count(), 5, "{text:?}");
        assert_eq!(text.matches('\n').count(), 1);
        let mut log = StatusLine {
            tty: false,
            next: t(0),
        };
        let mut out = Vec::new();
        for ms in (0..=12_000).step_by(10) {
            log.show(t(ms), "x", &mut out);
        }
        log.end(&mut out);
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "x\nx\nx\n",
            "every 5 s, no returns"
        );
    }

    #[test]
    fn rate_meter_measures_between_counter_reports() {
        let mut m = RateMeter::default();
        let c = |unicast, acked, polls| DongleCounters {
            unicast,
            acked,
            polls,
            broadcast: 100,
            ..DongleCounters::default()
        };
        m.update(Timestamp::from_millis(1000), c(1000, 900, 10), false);
        assert_eq!((m.pps, m.ack), (0.0, None), "one report is no rate");
        m.update(Timestamp::from_millis(2000), c(1500, 1300, 60), false);
        assert_eq!(m.pps, 500.0);
        assert_eq!(m.ack, Some(0.8));
        // UDP: acks are echoes of polls.
        m.update(Timestamp::from_millis(3000), c(2000, 1350, 110), true);
        assert_eq!(m.ack, Some(1.0));
    }
}
