//! The control loop of a flight, sans-IO: `now`, the [`Uplink`] and a [`PoseSource`] go in,
//! packets go out through the uplink and a [`TickOutput`] (records, events, fault hooks) comes
//! back. A harness steps it at 100 Hz on a virtual or a real clock; the loop cannot tell a
//! simulated fleet from real Crazyflies.
//!
//! Phases: **connecting** (every link up, every rigid body seen fresh), **take-off** (TAKEOFF_2
//! broadcast with the scenario's command repeats), **mission** (timeline, health, planner, one
//! latest-wins setpoint per agent, safety monitor), **landing** (notify-setpoints-stop then
//! LAND_2 to each agent, plus a repeated LAND_2 broadcast), **done**. External positions are
//! broadcast packed from the mocap poses in every phase but the last.
//!
//! Scripted failures are not applied by the loop: at their time it names them in
//! [`TickOutput::inject`] and the harness acts them out (in a dry run on the simulated
//! Crazyflie; live, on nothing). The loop only reacts to what it then measures: a lost link,
//! a stale pose, a tracking error beyond the limit. A failed agent becomes a singular agent
//! where it was measured, and is told to hover or land as the scenario says.

use std::collections::BTreeMap;
use std::time::Duration;

use streamline_core::{PoseSource, Timestamp};
use streamline_crtp::Command;
use streamline_crtp::hl::HlCommand;
use streamline_crtp::localization::{LocalizationGeneric, pose_packets, position_packets};
use streamline_crtp::setpoint::{FullState, GenericSetpoint, NotifySetpointsStop};
use streamline_flow::{
    AgentId, Phase as PlanPhase, Plan, PlanInput, Planner as FlowPlanner, Point3, Shaper,
    SingularAgent, TeamAgent, TeamId, TeamInput,
};
use thiserror::Error;

use crate::config::{ExternalPose, FailureKind, OnFailure, Role, Scenario, SetpointKind, Vec2};
use crate::rehearse::{
    Closest, PlannerChoice, RehearseError, Replan, build_planner, exclusion_radius,
    goal_line_heading, past_goal_line, planner_name, shaping_options, warning_kind,
};
use crate::uplink::{AgentIndex, Uplink, UplinkEvent};

/// Settings of the loop that do not come from the scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightOptions {
    /// Loop period (default 10 ms, 100 Hz).
    pub tick: Duration,
    /// Give up when not every link is up and every body seen by then (default 10 s).
    pub connect_timeout: Duration,
    /// Time between the end of the take-off manoeuvre and the mission start (default 0.5 s).
    pub settle: Duration,
    /// Time the mission goes on after every goal is reached, so that the measured positions
    /// settle (default 1.5 s).
    pub linger: Duration,
    /// How long a safety hold lasts before everyone lands (default 2 s).
    pub hold: Duration,
    /// Id of each agent in packed external-position packets (the low byte of its radio
    /// address), indexed like [`Scenario::agents`].
    pub packed_ids: Vec<u8>,
    /// Which planner flies.
    pub planner: PlannerChoice,
    /// CRTP protocol version of the Crazyflies (selects GO_TO_2), default 12.
    pub protocol_version: u8,
}

impl FlightOptions {
    /// Defaults for `agents` agents whose packed ids are `1..=agents`.
    pub fn new(packed_ids: Vec<u8>) -> FlightOptions {
        FlightOptions {
            tick: Duration::from_millis(10),
            connect_timeout: Duration::from_secs(10),
            settle: Duration::from_millis(500),
            linger: Duration::from_millis(1500),
            hold: Duration::from_secs(2),
            packed_ids,
            planner: PlannerChoice::Scenario,
            protocol_version: 12,
        }
    }
}

/// Why a flight cannot start or go on.
#[derive(Debug, Error)]
pub enum FlightError {
    /// The planner could not be built.
    #[error(transparent)]
    Planner(#[from] RehearseError),
    /// The options do not match the scenario.
    #[error("{0}")]
    Options(String),
}

/// Where the flight is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FlightPhase {
    /// Waiting for every link and every rigid body.
    Connecting,
    /// Take-off commanded, climbing.
    TakingOff,
    /// Streaming the planner's setpoints.
    Mission,
    /// Notify-stop and land sent; descending.
    Landing,
    /// Finished.
    Done,
}

impl FlightPhase {
    /// Lower-case name for records.
    pub fn name(self) -> &'static str {
        match self {
            FlightPhase::Connecting => "connecting",
            FlightPhase::TakingOff => "takeoff",
            FlightPhase::Mission => "mission",
            FlightPhase::Landing => "landing",
            FlightPhase::Done => "done",
        }
    }
}

/// The role an agent plays at one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AgentRole {
    /// Planned by the planner.
    Cooperative,
    /// On its scripted path.
    Noncooperative,
    /// Failed: singular where it failed.
    Failed,
}

impl AgentRole {
    /// Name for records: `cooperative`, `noncooperative`, `failed`.
    pub fn name(self) -> &'static str {
        match self {
            AgentRole::Cooperative => "cooperative",
            AgentRole::Noncooperative => "noncooperative",
            AgentRole::Failed => "failed",
        }
    }
}

/// Why the loop declared an agent failed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FailureReason {
    /// The link was lost (silence beyond the threshold).
    LinkLost,
    /// No tracked pose fresher than the staleness limit.
    PoseStale {
        /// age of the latest tracked pose, seconds (infinite when never seen)
        age_s: f64,
    },
    /// Measured position too far from the setpoint.
    TrackingError {
        /// distance, metres
        error_m: f64,
    },
}

impl FailureReason {
    /// Snake-case name for records.
    pub fn name(&self) -> &'static str {
        match self {
            FailureReason::LinkLost => "link_lost",
            FailureReason::PoseStale { .. } => "pose_stale",
            FailureReason::TrackingError { .. } => "tracking_error",
        }
    }
}

/// What happened, for `events.jsonl`.
#[derive(Debug, Clone, PartialEq)]
pub enum EventKind {
    /// The flight entered a phase.
    Phase(FlightPhase),
    /// An agent's link came up.
    Connected,
    /// An agent's link was lost.
    LinkLost {
        /// silence when detected, seconds
        silent_s: f64,
    },
    /// A lost link answered again.
    LinkRecovered,
    /// A scripted failure is due: handed to the harness through [`TickOutput::inject`].
    FailureScripted {
        /// what the timeline says
        kind: FailureKind,
        /// the timeline's time, mission seconds
        mission_t_s: f64,
    },
    /// The loop declared an agent failed.
    FailureDetected {
        /// why
        reason: FailureReason,
        /// where it becomes singular, metres, world frame
        position: [f64; 3],
        /// mission time, seconds
        mission_t_s: f64,
    },
    /// A failed agent was told to hover or land.
    Told {
        /// what
        action: OnFailure,
    },
    /// A team's field was rebuilt.
    Replan {
        /// team name
        team: String,
        /// the Theorem 1 certificate
        certificate: streamline_flow::Certificate,
    },
    /// An agent's setpoint reached its goal.
    GoalReached {
        /// mission time, seconds
        mission_t_s: f64,
    },
    /// The safety monitor held the team.
    SafetyHold {
        /// why
        reason: String,
    },
    /// Something worth knowing.
    Warning {
        /// what
        message: String,
    },
    /// The operator interrupted the flight (Ctrl-C): everyone lands where they are.
    Interrupted,
    /// A second interrupt: emergency stop broadcast, motors off.
    EmergencyStop,
    /// The flight stopped before its mission.
    Aborted {
        /// why
        reason: String,
    },
}

/// One event.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightEvent {
    /// Run time (since the loop's first tick), seconds.
    pub t_s: f64,
    /// Which agent, where it applies.
    pub agent: Option<AgentIndex>,
    /// What.
    pub kind: EventKind,
}

/// One agent at one tick, for `flight.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// Run time, seconds.
    pub t_s: f64,
    /// Which agent.
    pub agent: AgentIndex,
    /// Its role.
    pub role: AgentRole,
    /// Setpoint sent (or held), metres, world frame.
    pub desired: Option<[f64; 3]>,
    /// Latest tracked mocap position, metres, world frame.
    pub measured: Option<[f64; 3]>,
}

/// What one tick produced.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TickOutput {
    /// One row per agent (from take-off on).
    pub rows: Vec<Row>,
    /// Events of this tick.
    pub events: Vec<FlightEvent>,
    /// Scripted failures due now, for the harness to act out.
    pub inject: Vec<(AgentIndex, FailureKind)>,
    /// True once the flight is over.
    pub done: bool,
}

/// Largest tracking error seen.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingMax {
    /// Distance between setpoint and measured position, metres.
    pub error_m: f64,
    /// Run time, seconds.
    pub t_s: f64,
    /// Crazyflie id.
    pub agent: String,
}

/// What the flight measured, for `summary.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightSummary {
    /// `flow` or `orca`.
    pub planner: &'static str,
    /// Ticks run.
    pub ticks: u64,
    /// Run time of the last tick, seconds.
    pub duration_s: f64,
    /// Run time the mission started, seconds.
    pub mission_start_s: Option<f64>,
    /// Mission length, seconds.
    pub mission_s: f64,
    /// Closest measured approach of two healthy agents of one team during the mission.
    pub cooperative: Option<Closest>,
    /// Closest measured approach of two healthy agents of different cooperative teams (TVC)
    /// during the mission; held to the same minimum separation as teammates.
    pub cross_team: Option<Closest>,
    /// Closest measured approach of a healthy agent to a singular agent's exclusion circle
    /// (distance minus radius; negative inside).
    pub to_singular: Option<Closest>,
    /// Certificates issued at replans (times are run times).
    pub replans: Vec<Replan>,
    /// Per cooperative agent, run time it was first measured within the goal tolerance of
    /// its goal; `None` if never (failed agents are listed as `None` too).
    pub goals: Vec<(String, Option<f64>)>,
    /// Largest tracking error of a healthy agent during the mission.
    pub max_tracking_error: Option<TrackingMax>,
    /// Agents declared failed: id, run time, reason.
    pub failures: Vec<(String, f64, &'static str)>,
    /// Planner warnings by kind.
    pub warnings: BTreeMap<&'static str, u64>,
    /// Safety holds.
    pub safety_holds: u64,
    /// The separation bound `2 (eta + mu)`, metres.
    pub required_m: f64,
    /// The safety monitor's minimum separation, metres.
    pub min_separation_m: f64,
    /// Whether the flight was aborted before its mission.
    pub aborted: bool,
}

#[derive(Debug, Clone)]
struct AgentState {
    role: AgentRole,
    connected: bool,
    lost: bool,
    failed_at: Option<Point3>,
    arrived: bool,
    reached: Option<f64>,
    /// The reference flown: what the setpoints carry and tracking is measured against.
    desired: Option<Point3>,
    velocity: Point3,
    /// acceleration feed-forward of the reference, m/s², world frame
    acceleration: Point3,
    /// The planner's (or the path's) position and velocity, which `shaper` turns into the
    /// reference (`desired`, `velocity`, `acceleration`).
    planned: Option<(Point3, Point3)>,
    shaper: Shaper,
    measured: Option<Point3>,
    /// latest tracked attitude, `[x, y, z, w]`, body to world
    attitude: [f64; 4],
    /// age of the latest tracked pose, seconds (infinite before the first)
    pose_age_s: f64,
    /// warned that the ack rate is below the scenario's minimum (until it recovers)
    ack_low: bool,
    /// warned that the mocap rate is below the scenario's minimum (until it recovers)
    mocap_low: bool,
}

/// The control loop of one flight.
pub struct Flight {
    scenario: Scenario,
    options: FlightOptions,
    planner: Box<dyn FlowPlanner>,
    plan: Plan,
    phase: FlightPhase,
    agents: Vec<AgentState>,
    bodies: Vec<String>,
    start: Option<Timestamp>,
    phase_since: Timestamp,
    mission_start: Option<Timestamp>,
    all_arrived_at: Option<Timestamp>,
    hold_since: Option<Timestamp>,
    next_pose_broadcast: Timestamp,
    fired: Vec<bool>,
    team_agents: Vec<Vec<TeamAgent>>,
    events_in: Vec<UplinkEvent>,
    summary: FlightSummary,
    radius: f64,
    /// Interrupts requested and not yet acted on / acted on.
    interrupts: (u32, u32),
    /// Whether the landing's backup broadcast went out.
    land_broadcast: bool,
    /// When the references were last advanced.
    last_shaped: Option<Timestamp>,
}

fn p3(v: Vec2, z: f64) -> Point3 {
    Point3::new(v.x, v.y, z)
}

fn arr(p: Point3) -> [f64; 3] {
    [p.x, p.y, p.z]
}

fn dist_xy(a: Point3, b: Point3) -> f64 {
    (a.x - b.x).hypot(a.y - b.y)
}

fn dist3(a: Point3, b: Point3) -> f64 {
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt()
}

fn keep_min(slot: &mut Option<Closest>, d: f64, t_s: f64, a: &str, b: &str) {
    if slot.as_ref().is_none_or(|c| d < c.distance_m) {
        *slot = Some(Closest {
            distance_m: d,
            t_s,
            a: a.to_string(),
            b: b.to_string(),
        });
    }
}

/// Seconds of `d`, rounded so that whole milliseconds print as such (5.69, not
/// 5.6899999999999995 as `Duration::as_secs_f64` gives).
fn seconds(d: Duration) -> f64 {
    d.as_nanos() as f64 / 1e9
}

fn secs(d: f64) -> Duration {
    Duration::try_from_secs_f64(d.max(0.0)).unwrap_or(Duration::MAX)
}

impl Flight {
    /// A flight of `scenario`; nothing is sent before the first [`Flight::tick`].
    pub fn new(scenario: &Scenario, options: FlightOptions) -> Result<Flight, FlightError> {
        let n = scenario.agents().len();
        if options.packed_ids.len() != n {
            return Err(FlightError::Options(format!(
                "{} packed ids for {n} agents",
                options.packed_ids.len()
            )));
        }
        let planner = build_planner(scenario, options.planner)?;
        let plan = Plan::new(planner.mode());
        let bodies = scenario
            .agents()
            .iter()
            .map(|a| {
                scenario
                    .fleet()
                    .get(&a.id)
                    .map_or_else(|| a.id.clone(), |c| c.rigid_body.clone())
            })
            .collect();
        let agents = scenario
            .agents()
            .iter()
            .map(|a| AgentState {
                role: match a.role {
                    Role::Cooperative => AgentRole::Cooperative,
                    Role::Noncooperative => AgentRole::Noncooperative,
                },
                connected: false,
                lost: false,
                failed_at: None,
                arrived: false,
                reached: None,
                desired: None,
                velocity: Point3::new(0.0, 0.0, 0.0),
                acceleration: Point3::new(0.0, 0.0, 0.0),
                planned: None,
                shaper: Shaper::new(shaping_options(scenario)),
                measured: None,
                attitude: [0.0, 0.0, 0.0, 1.0],
                pose_age_s: f64::INFINITY,
                ack_low: false,
                mocap_low: false,
            })
            .collect();
        let summary = FlightSummary {
            planner: planner_name(scenario, options.planner),
            ticks: 0,
            duration_s: 0.0,
            mission_start_s: None,
            mission_s: 0.0,
            cooperative: None,
            cross_team: None,
            to_singular: None,
            replans: Vec::new(),
            goals: Vec::new(),
            max_tracking_error: None,
            failures: Vec::new(),
            warnings: BTreeMap::new(),
            safety_holds: 0,
            required_m: scenario.safety().separation_bound_m(),
            min_separation_m: scenario.safety().min_separation_m,
            aborted: false,
        };
        Ok(Flight {
            radius: exclusion_radius(scenario.mode()),
            fired: vec![false; scenario.timeline().events.len()],
            team_agents: vec![Vec::new(); scenario.teams().len()],
            scenario: scenario.clone(),
            options,
            planner,
            plan,
            phase: FlightPhase::Connecting,
            agents,
            bodies,
            start: None,
            phase_since: Timestamp::ZERO,
            mission_start: None,
            all_arrived_at: None,
            hold_since: None,
            next_pose_broadcast: Timestamp::ZERO,
            events_in: Vec::new(),
            summary,
            interrupts: (0, 0),
            land_broadcast: false,
            last_shaped: None,
        })
    }

    /// The operator asks to stop (Ctrl-C). The first request lands everyone in place at the
    /// next tick (before take-off: nothing flies and the flight ends); a second one
    /// broadcasts an emergency stop (motors off) and ends the flight.
    pub fn interrupt(&mut self) {
        self.interrupts.0 += 1;
    }

    /// The current phase.
    pub fn phase(&self) -> FlightPhase {
        self.phase
    }

    /// The rigid-body name of each agent, indexed like [`Scenario::agents`].
    pub fn bodies(&self) -> &[String] {
        &self.bodies
    }

    /// What was measured so far (final after [`TickOutput::done`]).
    pub fn summary(&self) -> FlightSummary {
        let mut s = self.summary.clone();
        s.goals = self
            .scenario
            .agents()
            .iter()
            .zip(&self.agents)
            .filter(|(a, _)| a.role == Role::Cooperative)
            .map(|(a, st)| (a.id.clone(), st.reached))
            .collect();
        s
    }

    /// Run one tick at `now` (non-decreasing from call to call).
    pub fn tick<U, P>(&mut self, now: Timestamp, uplink: &mut U, poses: &P) -> TickOutput
    where
        U: Uplink + ?Sized,
        P: PoseSource + ?Sized,
    {
        let mut out = TickOutput::default();
        let start = *self.start.get_or_insert(now);
        let t_s = seconds(now.saturating_since(start));
        if self.summary.ticks == 0 {
            self.phase_since = now;
            self.event(
                &mut out,
                t_s,
                None,
                EventKind::Phase(FlightPhase::Connecting),
            );
        }
        self.summary.ticks += 1;
        self.summary.duration_s = t_s;
        if self.phase == FlightPhase::Done {
            out.done = true;
            return out;
        }
        self.link_events(&mut out, t_s, uplink);
        let fresh = self.read_poses(now, poses);
        if self.phase >= FlightPhase::TakingOff {
            self.mocap_rates(&mut out, now, t_s, poses);
        }
        if self.interrupts.0 > self.interrupts.1 {
            self.interrupts.1 = self.interrupts.0;
            if self.interrupts.0 >= 2 {
                let stop = LocalizationGeneric::EmergencyStop.encode();
                uplink.broadcast(&[stop], self.repeats());
                for i in 0..self.agents.len() {
                    let _ = uplink.queue(i, stop);
                }
                self.event(&mut out, t_s, None, EventKind::EmergencyStop);
                self.enter(&mut out, now, t_s, FlightPhase::Done);
                out.done = true;
                return out;
            }
            self.event(&mut out, t_s, None, EventKind::Interrupted);
            match self.phase {
                FlightPhase::Connecting => {
                    self.summary.aborted = true;
                    self.enter(&mut out, now, t_s, FlightPhase::Done);
                    out.done = true;
                    return out;
                }
                FlightPhase::TakingOff | FlightPhase::Mission => {
                    self.hold(now);
                    self.land(now, t_s, uplink, &mut out);
                }
                FlightPhase::Landing | FlightPhase::Done => {}
            }
        }
        self.broadcast_poses(now, uplink);

        match self.phase {
            FlightPhase::Connecting => {
                let linked = self.agents.iter().all(|a| a.connected);
                if linked && fresh.iter().all(|f| *f) {
                    let f = *self.scenario.flight();
                    let cmd = HlCommand::takeoff(
                        f.altitude_m as f32,
                        f.takeoff_duration_s as f32,
                        0,
                        None,
                    );
                    uplink.broadcast(&[cmd.encode()], self.repeats());
                    for (i, a) in self.scenario.agents().iter().enumerate() {
                        self.agents[i].desired = Some(p3(a.start, f.altitude_m));
                    }
                    self.enter(&mut out, now, t_s, FlightPhase::TakingOff);
                } else if now.saturating_since(self.phase_since) > self.options.connect_timeout {
                    let missing: Vec<&str> = self
                        .scenario
                        .agents()
                        .iter()
                        .zip(&self.agents)
                        .zip(&fresh)
                        .filter(|((_, s), f)| !s.connected || !**f)
                        .map(|((a, _), _)| a.id.as_str())
                        .collect();
                    self.summary.aborted = true;
                    let reason = format!(
                        "not connected or no fresh pose after {:.1} s: {}",
                        self.options.connect_timeout.as_secs_f64(),
                        missing.join(", ")
                    );
                    self.event(&mut out, t_s, None, EventKind::Aborted { reason });
                    self.enter(&mut out, now, t_s, FlightPhase::Done);
                }
            }
            FlightPhase::TakingOff => {
                let f = self.scenario.flight();
                let climb = secs(f.takeoff_duration_s) + self.options.settle;
                if now.saturating_since(self.phase_since) >= climb {
                    self.mission_start = Some(now);
                    self.summary.mission_start_s = Some(t_s);
                    self.enter(&mut out, now, t_s, FlightPhase::Mission);
                    self.mission(now, t_s, uplink, &mut out);
                }
            }
            FlightPhase::Mission => self.mission(now, t_s, uplink, &mut out),
            FlightPhase::Landing => {
                let f = self.scenario.flight();
                let since = now.saturating_since(self.phase_since);
                // Backup for agents whose reliable queue is stuck: a repeated broadcast land,
                // once the unicast notify-stop has had time to arrive (a LAND before it would
                // be overridden by the streamed setpoint's priority).
                if since >= Duration::from_millis(300) && !self.land_broadcast {
                    self.land_broadcast = true;
                    let land = HlCommand::land(0.0, f.landing_duration_s as f32, 0, None);
                    uplink.broadcast(&[land.encode()], self.repeats());
                }
                if since >= secs(f.landing_duration_s) + Duration::from_secs(1) {
                    self.enter(&mut out, now, t_s, FlightPhase::Done);
                }
            }
            FlightPhase::Done => {}
        }
        for (i, a) in self.agents.iter().enumerate() {
            if self.phase >= FlightPhase::TakingOff {
                out.rows.push(Row {
                    t_s,
                    agent: i,
                    role: a.role,
                    desired: a.desired.map(arr),
                    measured: a.measured.map(arr),
                });
            }
        }
        out.done = self.phase == FlightPhase::Done;
        out
    }

    fn repeats(&self) -> u8 {
        self.scenario.radio().command_repeats.clamp(1, 255) as u8
    }

    fn event(&self, out: &mut TickOutput, t_s: f64, agent: Option<AgentIndex>, kind: EventKind) {
        out.events.push(FlightEvent { t_s, agent, kind });
    }

    fn enter(&mut self, out: &mut TickOutput, now: Timestamp, t_s: f64, phase: FlightPhase) {
        self.phase = phase;
        self.phase_since = now;
        self.event(out, t_s, None, EventKind::Phase(phase));
    }

    fn link_events<U: Uplink + ?Sized>(&mut self, out: &mut TickOutput, t_s: f64, uplink: &mut U) {
        self.events_in.clear();
        uplink.drain_events(&mut self.events_in);
        let events = std::mem::take(&mut self.events_in);
        for e in &events {
            match e {
                UplinkEvent::Connected { agent } => {
                    if let Some(a) = self.agents.get_mut(*agent) {
                        a.connected = true;
                        self.event(out, t_s, Some(*agent), EventKind::Connected);
                    }
                }
                UplinkEvent::Lost { agent, silent_s } => {
                    if let Some(a) = self.agents.get_mut(*agent) {
                        a.lost = true;
                        let kind = EventKind::LinkLost {
                            silent_s: *silent_s,
                        };
                        self.event(out, t_s, Some(*agent), kind);
                    }
                }
                UplinkEvent::Recovered { agent } => {
                    if let Some(a) = self.agents.get_mut(*agent) {
                        a.lost = false;
                        self.event(out, t_s, Some(*agent), EventKind::LinkRecovered);
                    }
                }
                UplinkEvent::Quality { agent, ack_rate } => {
                    let min = self.scenario.safety().ack_rate_min;
                    let id = self.scenario.agents().get(*agent).map(|a| a.id.clone());
                    if let (Some(a), Some(rate), Some(id)) =
                        (self.agents.get_mut(*agent), ack_rate, id)
                    {
                        let low = *rate < min && a.role != AgentRole::Failed;
                        if low && !a.ack_low {
                            let kind = EventKind::Warning {
                                message: format!("{id}: ack rate {rate:.3} below {min:.3}"),
                            };
                            out.events.push(FlightEvent {
                                t_s,
                                agent: Some(*agent),
                                kind,
                            });
                        }
                        a.ack_low = low;
                    }
                }
                UplinkEvent::Downlink { .. } => {}
                UplinkEvent::Trouble { agent, message } => {
                    let kind = EventKind::Warning {
                        message: format!("uplink: {message}"),
                    };
                    self.event(out, t_s, *agent, kind);
                }
            }
        }
        self.events_in = events;
    }

    /// Latest tracked positions; per agent, whether its pose is fresh.
    fn read_poses<P: PoseSource + ?Sized>(&mut self, now: Timestamp, poses: &P) -> Vec<bool> {
        let stale = secs(self.scenario.safety().mocap_stale_s);
        let mut fresh = Vec::with_capacity(self.agents.len());
        for (a, body) in self.agents.iter_mut().zip(&self.bodies) {
            let pose = poses
                .latest(body)
                .filter(|p| p.tracked && p.position.is_finite());
            if let Some(p) = pose {
                a.measured = Some(Point3::new(p.position.x, p.position.y, p.position.z));
                let q = p.orientation.normalized();
                a.attitude = [q.x, q.y, q.z, q.w];
                a.pose_age_s = now.saturating_since(p.received).as_secs_f64();
            } else {
                a.pose_age_s = f64::INFINITY;
            }
            fresh.push(pose.is_some_and(|p| now.saturating_since(p.received) <= stale));
        }
        fresh
    }

    /// Warn when a flying agent's mocap rate drops below the scenario's minimum (and again
    /// only after it recovered).
    fn mocap_rates<P: PoseSource + ?Sized>(
        &mut self,
        out: &mut TickOutput,
        now: Timestamp,
        t_s: f64,
        poses: &P,
    ) {
        let min = self.scenario.safety().mocap_rate_min_hz;
        for (i, (a, body)) in self.agents.iter_mut().zip(&self.bodies).enumerate() {
            let Some(st) = poses.stats(body, now) else {
                continue;
            };
            // The rate needs a window of poses to mean anything.
            if st.updates < 50 || a.role == AgentRole::Failed {
                continue;
            }
            let low = st.rate_hz < min;
            if low && !a.mocap_low {
                out.events.push(FlightEvent {
                    t_s,
                    agent: Some(i),
                    kind: EventKind::Warning {
                        message: format!(
                            "{body}: mocap rate {:.0} Hz below {min:.0} Hz",
                            st.rate_hz
                        ),
                    },
                });
            }
            a.mocap_low = low;
        }
    }

    fn broadcast_poses<U: Uplink + ?Sized>(&mut self, now: Timestamp, uplink: &mut U) {
        if now < self.next_pose_broadcast {
            return;
        }
        let radio = self.scenario.radio();
        let period = secs(1.0 / radio.external_pose_rate_hz.max(1.0));
        self.next_pose_broadcast =
            now.saturating_add(period.saturating_sub(Duration::from_micros(100)));
        let repeats = radio.pose_repeats.clamp(1, 255) as u8;
        let items: Vec<(u8, [f32; 3], [f32; 4])> = self
            .agents
            .iter()
            .zip(&self.options.packed_ids)
            .filter_map(|(a, id)| {
                let q = a.attitude.map(|v| v as f32);
                a.measured
                    .map(|p| (*id, [p.x as f32, p.y as f32, p.z as f32], q))
            })
            .collect();
        if items.is_empty() {
            return;
        }
        let packets = match radio.external_pose {
            ExternalPose::Position => position_packets(items.into_iter().map(|(id, p, _)| (id, p))),
            ExternalPose::Pose => pose_packets(items),
        };
        uplink.broadcast(&packets, repeats);
    }

    fn mission<U: Uplink + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        let Some(mission_start) = self.mission_start else {
            return;
        };
        let mt = seconds(now.saturating_since(mission_start));
        self.summary.mission_s = mt;
        let z = self.scenario.flight().altitude_m;

        // Timeline: hand due failures to the harness; the loop reacts only to what it measures.
        for (k, e) in self.scenario.timeline().events.iter().enumerate() {
            if !self.fired[k] && e.t_s <= mt {
                self.fired[k] = true;
                out.inject.push((e.agent, e.kind));
                let kind = EventKind::FailureScripted {
                    kind: e.kind,
                    mission_t_s: e.t_s,
                };
                out.events.push(FlightEvent {
                    t_s,
                    agent: Some(e.agent),
                    kind,
                });
            }
        }

        // Health of every healthy agent.
        let safety = *self.scenario.safety();
        for i in 0..self.agents.len() {
            if self.agents[i].role != AgentRole::Cooperative {
                continue;
            }
            let a = &self.agents[i];
            let reason = if a.lost {
                Some(FailureReason::LinkLost)
            } else if a.pose_age_s > safety.mocap_stale_s {
                Some(FailureReason::PoseStale {
                    age_s: a.pose_age_s,
                })
            } else {
                match (a.desired, a.measured) {
                    (Some(d), Some(m)) if dist3(d, m) > safety.tracking_error_limit_m => {
                        Some(FailureReason::TrackingError {
                            error_m: dist3(d, m),
                        })
                    }
                    _ => None,
                }
            };
            if let Some(reason) = reason {
                self.fail(i, reason, t_s, mt, uplink, out);
            }
        }

        let held = self.hold_since.is_some();
        if !held {
            self.plan_tick(now, t_s, mt, z, out);
        }

        // Non-cooperative agents follow their scripted paths.
        for p in &self.scenario.timeline().paths {
            if let Some(a) = self.agents.get_mut(p.agent) {
                if a.role == AgentRole::Noncooperative && !held {
                    let v = p.velocity_at(mt);
                    a.planned = Some((p3(p.position_at(mt), z), Point3::new(v.x, v.y, 0.0)));
                }
            }
        }

        if !held {
            self.shape(now);
        }

        // One latest-wins setpoint per agent still flying for us.
        for i in 0..self.agents.len() {
            let a = &self.agents[i];
            if a.role == AgentRole::Failed {
                continue;
            }
            if let Some(d) = a.desired {
                let packet = self.setpoint(d, a.velocity, a.acceleration);
                if let Err(e) = uplink.set_setpoint(i, packet) {
                    let kind = EventKind::Warning {
                        message: e.to_string(),
                    };
                    out.events.push(FlightEvent {
                        t_s,
                        agent: Some(i),
                        kind,
                    });
                }
            }
        }

        self.monitor(now, t_s, out);

        // Measured arrival at goals.
        let tol = self.scenario.flight().goal_tolerance_m;
        for (i, ag) in self.scenario.agents().iter().enumerate() {
            let a = &mut self.agents[i];
            if let (Some(g), Some(m), None, AgentRole::Cooperative) =
                (ag.goal, a.measured, a.reached, a.role)
            {
                if dist_xy(m, p3(g, z)) <= tol {
                    a.reached = Some(t_s);
                }
            }
        }

        let done = self
            .agents
            .iter()
            .all(|a| a.role != AgentRole::Cooperative || (a.arrived && a.reached.is_some()));
        let any_planned = self.agents.iter().any(|a| a.arrived);
        if done && any_planned {
            let at = *self.all_arrived_at.get_or_insert(now);
            if now.saturating_since(at) >= self.options.linger {
                self.land(now, t_s, uplink, out);
                return;
            }
        }
        let hold_over = self
            .hold_since
            .is_some_and(|h| now.saturating_since(h) >= self.options.hold);
        if hold_over || mt >= self.scenario.duration_s() {
            self.land(now, t_s, uplink, out);
        }
    }

    /// Advance every flying agent's reference towards its plan (the same filter the
    /// rehearsal flies, `rehearse::shaping_options`): the planner's output can change faster
    /// than a Crazyflie can follow.
    fn shape(&mut self, now: Timestamp) {
        let dt = self
            .last_shaped
            .map_or(0.0, |t| seconds(now.saturating_since(t)));
        self.last_shaped = Some(now);
        for a in &mut self.agents {
            let (AgentRole::Cooperative | AgentRole::Noncooperative, Some((p, v))) =
                (a.role, a.planned)
            else {
                continue;
            };
            if a.shaper.reference().is_none() {
                // Handed over at rest where take-off left it.
                a.shaper
                    .reset(a.desired.unwrap_or(p), Point3::new(0.0, 0.0, 0.0));
            }
            let r = a.shaper.step(p, v, dt);
            a.desired = Some(r.position);
            a.velocity = r.velocity;
            a.acceleration = r.acceleration;
        }
    }

    fn setpoint(&self, d: Point3, v: Point3, acc: Point3) -> streamline_crtp::Packet {
        match self.scenario.radio().setpoint {
            SetpointKind::Position => {
                GenericSetpoint::position(d.x as f32, d.y as f32, d.z as f32, 0.0).encode()
            }
            SetpointKind::FullState => GenericSetpoint::full_state(FullState {
                position: [d.x as f32, d.y as f32, d.z as f32],
                velocity: [v.x as f32, v.y as f32, v.z as f32],
                acceleration: [acc.x as f32, acc.y as f32, acc.z as f32],
                orientation: [0.0, 0.0, 0.0, 1.0],
                angular_rate: [0.0; 3],
            })
            .encode(),
        }
    }

    fn fail<U: Uplink + ?Sized>(
        &mut self,
        i: usize,
        reason: FailureReason,
        t_s: f64,
        mt: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        let z = self.scenario.flight().altitude_m;
        let Some(a) = self.agents.get_mut(i) else {
            return;
        };
        let at = a
            .measured
            .or(a.desired)
            .unwrap_or_else(|| Point3::new(0.0, 0.0, z));
        a.role = AgentRole::Failed;
        a.failed_at = Some(at);
        a.desired = Some(at);
        a.velocity = Point3::new(0.0, 0.0, 0.0);
        a.acceleration = Point3::new(0.0, 0.0, 0.0);
        a.planned = None;
        let id = self.scenario.agents()[i].id.clone();
        self.summary.failures.push((id, t_s, reason.name()));
        out.events.push(FlightEvent {
            t_s,
            agent: Some(i),
            kind: EventKind::FailureDetected {
                reason,
                position: arr(at),
                mission_t_s: mt,
            },
        });
        let action = self.scenario.safety().on_failure;
        let stop = NotifySetpointsStop {
            remain_valid_ms: 100,
        }
        .encode();
        let then = match action {
            OnFailure::Hover => HlCommand::go_to(
                [at.x as f32, at.y as f32, at.z as f32],
                0.0,
                1.0,
                false,
                false,
                0,
                self.options.protocol_version,
            ),
            OnFailure::Land => HlCommand::land(
                0.0,
                self.scenario.flight().landing_duration_s as f32,
                0,
                None,
            ),
        };
        for p in [stop, then.encode()] {
            if let Err(e) = uplink.queue(i, p) {
                out.events.push(FlightEvent {
                    t_s,
                    agent: Some(i),
                    kind: EventKind::Warning {
                        message: e.to_string(),
                    },
                });
            }
        }
        out.events.push(FlightEvent {
            t_s,
            agent: Some(i),
            kind: EventKind::Told { action },
        });
    }

    fn singular(&self) -> Vec<SingularAgent> {
        let mut singular = Vec::new();
        for (i, a) in self.agents.iter().enumerate() {
            let at = match a.role {
                AgentRole::Failed => a.failed_at,
                AgentRole::Noncooperative => a.measured.or(a.desired),
                AgentRole::Cooperative => None,
            };
            if let Some(position) = at {
                singular.push(SingularAgent {
                    id: AgentId(i as u32),
                    position,
                    radius: self.radius,
                });
            }
        }
        singular
    }

    fn plan_tick(&mut self, now: Timestamp, t_s: f64, mt: f64, z: f64, out: &mut TickOutput) {
        let singular = self.singular();
        let agents = self.scenario.agents();
        let goal_line = goal_line_heading(
            &self.scenario,
            planner_name(&self.scenario, self.options.planner),
        );
        for (ti, team) in self.scenario.teams().iter().enumerate() {
            self.team_agents[ti].clear();
            if team.role != Role::Cooperative {
                continue;
            }
            for &i in &team.members {
                let st = &self.agents[i];
                // As rehearsed: an agent whose streamline ended on its goal line leaves the
                // plan; planners that steer to goals themselves (TVNC, TVC, ORCA) keep arrived
                // agents, which teammates wrap and other teams avoid.
                if st.role != AgentRole::Cooperative || (st.arrived && goal_line.is_some()) {
                    continue;
                }
                let Some(position) = st.measured.or(st.desired) else {
                    continue;
                };
                let goal = agents[i].goal.map_or(position, |g| p3(g, z));
                self.team_agents[ti].push(TeamAgent {
                    id: AgentId(i as u32),
                    position,
                    goal,
                });
            }
        }
        let teams: Vec<TeamInput<'_>> = self
            .team_agents
            .iter()
            .enumerate()
            .filter(|(ti, _)| self.scenario.teams()[*ti].role == Role::Cooperative)
            .map(|(ti, a)| TeamInput {
                id: TeamId(ti as u32),
                agents: a,
            })
            .collect();
        let input = PlanInput {
            now,
            teams: &teams,
            singular: &singular,
        };
        if let Err(e) = self.planner.tick(&input, &mut self.plan) {
            out.events.push(FlightEvent {
                t_s,
                agent: None,
                kind: EventKind::SafetyHold {
                    reason: format!("planner error: {e}"),
                },
            });
            self.summary.safety_holds += 1;
            self.hold(now);
            return;
        }
        let tol = self.scenario.flight().goal_tolerance_m;
        for sp in &self.plan.setpoints {
            let i = sp.id.0 as usize;
            let Some(a) = self.agents.get_mut(i) else {
                continue;
            };
            if a.arrived {
                // Held on the goal the planner keeps it at.
                a.planned = Some((sp.position, Point3::new(0.0, 0.0, 0.0)));
                continue;
            }
            a.planned = Some((sp.position, sp.velocity));
            let goal = agents.get(i).and_then(|ag| ag.goal);
            let reached = goal.is_some_and(|g| dist_xy(sp.position, p3(g, z)) <= tol.min(0.05));
            // Streamline planners ignore goals: the path ends on the goal line (as rehearsed).
            let line_end = match (goal, goal_line) {
                (Some(g), Some(h)) => past_goal_line(sp.position, g, h),
                _ => false,
            };
            if !a.arrived && (reached || line_end || sp.phase == PlanPhase::Arrived) {
                a.arrived = true;
                // Held where the plan ends; the reference comes to rest there.
                a.planned = Some((sp.position, Point3::new(0.0, 0.0, 0.0)));
                out.events.push(FlightEvent {
                    t_s,
                    agent: Some(i),
                    kind: EventKind::GoalReached { mission_t_s: mt },
                });
            }
        }
        for d in &self.plan.diagnostics.teams {
            if let (true, Some(c)) = (d.replanned, &d.certificate) {
                let team = self
                    .scenario
                    .teams()
                    .get(d.team.0 as usize)
                    .map_or_else(String::new, |t| t.name.clone());
                self.summary.replans.push(Replan {
                    t_s,
                    team: team.clone(),
                    certificate: c.clone(),
                });
                out.events.push(FlightEvent {
                    t_s,
                    agent: None,
                    kind: EventKind::Replan {
                        team,
                        certificate: c.clone(),
                    },
                });
            }
        }
        for w in &self.plan.diagnostics.warnings {
            *self.summary.warnings.entry(warning_kind(w)).or_default() += 1;
        }
    }

    fn hold(&mut self, now: Timestamp) {
        if self.hold_since.is_some() {
            return;
        }
        self.hold_since = Some(now);
        for a in &mut self.agents {
            if a.role != AgentRole::Failed {
                a.desired = a.measured.or(a.desired);
                a.velocity = Point3::new(0.0, 0.0, 0.0);
                a.acceleration = Point3::new(0.0, 0.0, 0.0);
            }
        }
    }

    /// Measured separations, tracking error and geofence; a breach holds the team.
    fn monitor(&mut self, now: Timestamp, t_s: f64, out: &mut TickOutput) {
        let agents = self.scenario.agents();
        let mut breach: Option<String> = None;
        let singular = self.singular();
        for team in self
            .scenario
            .teams()
            .iter()
            .filter(|t| t.role == Role::Cooperative)
        {
            for (x, &i) in team.members.iter().enumerate() {
                let si = &self.agents[i];
                let (AgentRole::Cooperative, Some(pi)) = (si.role, si.measured) else {
                    continue;
                };
                for &j in &team.members[x + 1..] {
                    let sj = &self.agents[j];
                    if let (AgentRole::Cooperative, Some(pj)) = (sj.role, sj.measured) {
                        let d = dist_xy(pi, pj);
                        keep_min(
                            &mut self.summary.cooperative,
                            d,
                            t_s,
                            &agents[i].id,
                            &agents[j].id,
                        );
                        if d < self.summary.min_separation_m && breach.is_none() {
                            breach = Some(format!(
                                "{} and {} are {d:.3} m apart (minimum {:.3} m)",
                                agents[i].id, agents[j].id, self.summary.min_separation_m
                            ));
                        }
                    }
                }
                for sg in &singular {
                    let d = dist_xy(pi, sg.position) - sg.radius;
                    let other = &agents[sg.id.0 as usize].id;
                    keep_min(&mut self.summary.to_singular, d, t_s, &agents[i].id, other);
                }
                if let Some(dp) = si.desired {
                    let e = dist3(dp, pi);
                    if self
                        .summary
                        .max_tracking_error
                        .as_ref()
                        .is_none_or(|m| e > m.error_m)
                    {
                        self.summary.max_tracking_error = Some(TrackingMax {
                            error_m: e,
                            t_s,
                            agent: agents[i].id.clone(),
                        });
                    }
                }
                let g = self.scenario.geofence();
                let inside = (0..3).all(|k| {
                    let v = arr(pi)[k];
                    g.min_m[k] <= v && v <= g.max_m[k]
                });
                if !inside && breach.is_none() {
                    breach = Some(format!(
                        "{} left the geofence at ({:.2}, {:.2}, {:.2})",
                        agents[i].id, pi.x, pi.y, pi.z
                    ));
                }
            }
        }
        // Agents of different cooperative teams (TVC): each team wraps the other only while it
        // sees it, so the monitor holds them to the same minimum as teammates.
        let coop: Vec<(usize, usize, Point3)> = self
            .scenario
            .teams()
            .iter()
            .enumerate()
            .filter(|(_, t)| t.role == Role::Cooperative)
            .flat_map(|(ti, t)| t.members.iter().map(move |&i| (ti, i)))
            .filter_map(
                |(ti, i)| match (self.agents[i].role, self.agents[i].measured) {
                    (AgentRole::Cooperative, Some(p)) => Some((ti, i, p)),
                    _ => None,
                },
            )
            .collect();
        for (k, &(ta, i, pi)) in coop.iter().enumerate() {
            for &(tb, j, pj) in &coop[k + 1..] {
                if ta == tb {
                    continue;
                }
                let d = dist_xy(pi, pj);
                keep_min(
                    &mut self.summary.cross_team,
                    d,
                    t_s,
                    &agents[i].id,
                    &agents[j].id,
                );
                if d < self.summary.min_separation_m && breach.is_none() {
                    breach = Some(format!(
                        "{} and {} (different teams) are {d:.3} m apart (minimum {:.3} m)",
                        agents[i].id, agents[j].id, self.summary.min_separation_m
                    ));
                }
            }
        }
        if let (Some(reason), None) = (breach, self.hold_since) {
            self.summary.safety_holds += 1;
            out.events.push(FlightEvent {
                t_s,
                agent: None,
                kind: EventKind::SafetyHold { reason },
            });
            self.hold(now);
        }
    }

    fn land<U: Uplink + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        let f = *self.scenario.flight();
        for i in 0..self.agents.len() {
            let stop = NotifySetpointsStop {
                remain_valid_ms: 100,
            }
            .encode();
            let land = HlCommand::land(0.0, f.landing_duration_s as f32, 0, None).encode();
            for p in [stop, land] {
                // A failed agent's queue may be stuck; the broadcast land covers it.
                let _ = uplink.queue(i, p);
            }
        }
        self.enter(out, now, t_s, FlightPhase::Landing);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{FleetSource, parse_scenario};
    use crate::uplink::RecordingUplink;
    use streamline_core::{BodyPose, PoseFrame, PoseTable, Quaternion, Vec3};
    use streamline_crtp::Packet;

    const FLEET: &str = r#"
[types.cf21]
battery_warning_v = 3.8
battery_critical_v = 3.7

[[crazyflies]]
id = "cf1"
uri = "radio://0/80/2M/E7E7E7E701"
initial_position_m = [-1.0, 0.3, 0.0]
type = "cf21"

[[crazyflies]]
id = "cf2"
uri = "radio://0/80/2M/E7E7E7E702"
initial_position_m = [-1.0, -0.3, 0.0]
type = "cf21"
"#;

    const SCENARIO: &str = r#"
duration_s = 20.0
mode = "sncf"
fleet.file = "fleet.toml"
arena = { x_m = [-2.5, 2.5], y_m = [-2.5, 2.5], z_m = [0.0, 2.0] }
flight = { altitude_m = 1.0, takeoff_duration_s = 2.0, landing_duration_s = 2.0 }
safety = { eta_m = 0.05, mu_m = 0.05, speed_limit_mps = 1.0, min_separation_m = 0.15, link_loss_s = 0.5 }
sncf = { speed_mps = 0.3, heading_deg = 0.0, exclusion_radius_m = 0.4 }

[[teams]]
name = "all"
members = ["cf1", "cf2"]
starts_m = [[-1.0, 0.3], [-1.0, -0.3]]
goals_m = [[1.0, 0.3], [1.0, -0.3]]

[[timeline.events]]
t_s = 1.0
agent = "cf2"
kind = "radio_silence"
"#;

    fn scenario(text: &str) -> Scenario {
        let mut resolve = |_: &str| {
            Ok(FleetSource {
                name: "fleet.toml".into(),
                text: FLEET.into(),
            })
        };
        parse_scenario(text, "s.toml", &mut resolve).unwrap()
    }

    /// Publish every agent at `at` (metres) with receive time `now`.
    fn publish(table: &PoseTable, now: Timestamp, at: &[(&str, [f64; 3])]) {
        for (name, p) in at {
            let pose = BodyPose::tracked(Vec3::new(p[0], p[1], p[2]), Quaternion::IDENTITY, now);
            table.publish(PoseFrame::single(name, pose));
        }
    }

    fn ms(v: u64) -> Timestamp {
        Timestamp::from_millis(v)
    }

    fn is_cmd(p: &Packet, port: u8) -> bool {
        p.port() == port
    }

    struct Rig {
        flight: Flight,
        up: RecordingUplink,
        table: PoseTable,
        now: u64,
        events: Vec<FlightEvent>,
        injected: Vec<(AgentIndex, FailureKind)>,
    }

    impl Rig {
        fn new(text: &str) -> Rig {
            let s = scenario(text);
            Rig {
                flight: Flight::new(&s, FlightOptions::new(vec![1, 2])).unwrap(),
                up: RecordingUplink::default(),
                table: PoseTable::new(),
                now: 0,
                events: Vec::new(),
                injected: Vec::new(),
            }
        }

        /// Tick once; every agent measured exactly at its last setpoint (perfect tracking)
        /// or at `start` before it has one.
        fn tick(&mut self) -> TickOutput {
            let now = ms(self.now);
            let mut at = Vec::new();
            for (i, name) in ["cf1", "cf2"].iter().enumerate() {
                let a = &self.flight.agents[i];
                let p = a
                    .desired
                    .map_or([-1.0, if i == 0 { 0.3 } else { -0.3 }, 0.0], arr);
                at.push((*name, p));
            }
            publish(&self.table, now, &at);
            let out = self.flight.tick(now, &mut self.up, &self.table);
            self.events.extend(out.events.iter().cloned());
            self.injected.extend(out.inject.iter().copied());
            self.now += 10;
            out
        }

        fn connect(&mut self) {
            self.up.pending.push(UplinkEvent::Connected { agent: 0 });
            self.up.pending.push(UplinkEvent::Connected { agent: 1 });
        }
    }

    #[test]
    fn waits_for_links_then_broadcasts_takeoff_with_the_repeats() {
        let mut r = Rig::new(SCENARIO);
        r.tick();
        assert_eq!(r.flight.phase(), FlightPhase::Connecting);
        // External positions go out even before take-off.
        let first = &r.up.broadcasts[0].0;
        assert!(first.iter().all(|p| is_cmd(p, 6)), "localization port");
        r.up.pending.push(UplinkEvent::Connected { agent: 0 });
        r.tick();
        assert_eq!(r.flight.phase(), FlightPhase::Connecting, "cf2 not up yet");
        r.up.pending.push(UplinkEvent::Connected { agent: 1 });
        r.tick();
        assert_eq!(r.flight.phase(), FlightPhase::TakingOff);
        let (packets, repeats) =
            r.up.broadcasts
                .iter()
                .find(|(p, _)| p.iter().any(|p| is_cmd(p, 8)))
                .unwrap();
        assert_eq!(*repeats, 15, "the scenario's default command repeats");
        assert_eq!(
            HlCommand::decode(&packets[0]).unwrap(),
            HlCommand::takeoff(1.0, 2.0, 0, None)
        );
        assert!(r.up.setpoints.is_empty(), "no streaming during take-off");
    }

    #[test]
    fn connect_timeout_aborts_without_flying() {
        let mut r = Rig::new(SCENARIO);
        while !r.tick().done {
            assert!(r.now < 20_000, "never gave up");
        }
        assert!(r.flight.summary().aborted);
        assert!(
            r.events.iter().any(
                |e| matches!(&e.kind, EventKind::Aborted { reason } if reason.contains("cf1"))
            )
        );
        assert!(
            !r.up
                .broadcasts
                .iter()
                .any(|(p, _)| p.iter().any(|p| is_cmd(p, 8)))
        );
    }

    #[test]
    fn scripted_failure_is_handed_out_and_only_a_lost_link_fails_the_agent() {
        let mut r = Rig::new(SCENARIO);
        r.connect();
        while r.flight.phase() != FlightPhase::Mission {
            r.tick();
        }
        let start = r.now;
        // Setpoints stream to both agents, full-state type (type byte 6, the default).
        r.tick();
        assert_eq!(r.up.setpoints.len(), 2);
        assert_eq!(r.up.setpoints[&0].data().first(), Some(&6));
        while r.now < start + 1100 {
            r.tick();
        }
        assert_eq!(r.injected, vec![(1, FailureKind::RadioSilence)]);
        assert_eq!(
            r.flight.agents[1].role,
            AgentRole::Cooperative,
            "not yet seen"
        );
        r.up.pending.push(UplinkEvent::Lost {
            agent: 1,
            silent_s: 0.5,
        });
        r.tick();
        assert_eq!(r.flight.agents[1].role, AgentRole::Failed);
        let failed_at = r.flight.agents[1].failed_at.unwrap();
        // Told to hover: notify-stop then GO_TO at its position, in that order.
        let told: Vec<&Packet> =
            r.up.queued
                .iter()
                .filter(|(a, _)| *a == 1)
                .map(|(_, p)| p)
                .collect();
        assert!(NotifySetpointsStop::decode(told[0]).is_ok());
        match HlCommand::decode(told[1]).unwrap() {
            HlCommand::GoTo2 { x, y, .. } => {
                assert!((f64::from(x) - failed_at.x).abs() < 1e-3);
                assert!((f64::from(y) - failed_at.y).abs() < 1e-3);
            }
            other => panic!("{other:?}"),
        }
        // It is singular now: the team replans around it and it gets no more setpoints.
        let before = r.up.setpoint_count;
        r.tick();
        assert_eq!(r.up.setpoint_count, before + 1, "only cf1 streams");
        assert!(r.events.iter().any(|e| matches!(
            &e.kind,
            EventKind::Replan { certificate, .. } if certificate.agents == 1
        )));
        let s = r.flight.summary();
        assert_eq!(
            s.failures,
            vec![("cf2".to_string(), s.failures[0].1, "link_lost")]
        );
    }

    #[test]
    fn stale_pose_fails_an_agent() {
        let mut r = Rig::new(
            SCENARIO
                .replace("kind = \"radio_silence\"", "kind = \"crash\"")
                .as_str(),
        );
        r.connect();
        while r.flight.phase() != FlightPhase::Mission {
            r.tick();
        }
        // cf1's pose stops arriving: only cf2 is published from now on.
        for _ in 0..20 {
            let now = ms(r.now);
            let p = r.flight.agents[1].desired.map_or([0.0; 3], arr);
            publish(&r.table, now, &[("cf2", p)]);
            let out = r.flight.tick(now, &mut r.up, &r.table);
            r.events.extend(out.events);
            r.now += 10;
        }
        assert_eq!(r.flight.agents[0].role, AgentRole::Failed);
        assert!(r.events.iter().any(|e| matches!(
            e.kind,
            EventKind::FailureDetected {
                reason: FailureReason::PoseStale { .. },
                ..
            }
        ) && e.agent == Some(0)));
    }

    #[test]
    fn separation_breach_holds_then_lands_everyone() {
        let text = SCENARIO.replace(
            "link_loss_s = 0.5",
            "link_loss_s = 0.5, tracking_error_limit_m = 0.5",
        );
        let mut r = Rig::new(&text);
        r.connect();
        while r.flight.phase() != FlightPhase::Mission {
            r.tick();
        }
        // Both measured 0.1 m apart, near their setpoints: below the 0.15 m minimum.
        let now = ms(r.now);
        let x = r.flight.agents[0].desired.unwrap().x;
        publish(
            &r.table,
            now,
            &[("cf1", [x, 0.05, 1.0]), ("cf2", [x, -0.05, 1.0])],
        );
        let out = r.flight.tick(now, &mut r.up, &r.table);
        r.now += 10;
        assert!(
            out.events
                .iter()
                .any(|e| matches!(e.kind, EventKind::SafetyHold { .. }))
        );
        assert_eq!(r.flight.summary().safety_holds, 1);
        let c = r.flight.summary().cooperative.unwrap();
        assert!((c.distance_m - 0.1).abs() < 1e-9);
        let mut done = false;
        while !done {
            done = r.tick().done;
            assert!(r.now < 60_000);
        }
        let phases: Vec<FlightPhase> = r
            .events
            .iter()
            .filter_map(|e| match e.kind {
                EventKind::Phase(p) => Some(p),
                _ => None,
            })
            .collect();
        assert_eq!(
            &phases[phases.len() - 2..],
            &[FlightPhase::Landing, FlightPhase::Done]
        );
        // Each agent got notify-stop then LAND_2, reliably.
        for agent in 0..2 {
            let q: Vec<&Packet> =
                r.up.queued
                    .iter()
                    .filter(|(a, _)| *a == agent)
                    .map(|(_, p)| p)
                    .collect();
            let n = q.len();
            assert!(NotifySetpointsStop::decode(q[n - 2]).is_ok());
            assert!(matches!(
                HlCommand::decode(q[n - 1]).unwrap(),
                HlCommand::Land2 { .. }
            ));
        }
    }

    /// Two cooperative TVC teams of one agent each, side by side, both flying east.
    const TVC_SCENARIO: &str = r#"
duration_s = 20.0
mode = "tvc"
fleet.file = "fleet.toml"
arena = { x_m = [-2.5, 2.5], y_m = [-2.5, 2.5], z_m = [0.0, 2.0] }
flight = { altitude_m = 1.0, takeoff_duration_s = 2.0, landing_duration_s = 2.0 }
safety = { eta_m = 0.05, mu_m = 0.05, speed_limit_mps = 1.0, min_separation_m = 0.15, link_loss_s = 0.5, tracking_error_limit_m = 0.5 }
tvc = { speed_mps = 0.3, exclusion_radius_m = 0.3, delta_m = 0.15, n_tau = 3, dt_s = 0.5 }

[[teams]]
name = "north"
members = ["cf1"]
starts_m = [[-1.0, 0.3]]
goals_m = [[1.0, 0.3]]

[[teams]]
name = "south"
members = ["cf2"]
starts_m = [[-1.0, -0.3]]
goals_m = [[1.0, -0.3]]
"#;

    #[test]
    fn agents_of_different_teams_too_close_hold_the_team() {
        let mut r = Rig::new(TVC_SCENARIO);
        r.connect();
        while r.flight.phase() != FlightPhase::Mission {
            r.tick();
        }
        for _ in 0..5 {
            r.tick();
        }
        assert!(r.flight.summary().cooperative.is_none(), "no teammates");
        let c = r.flight.summary().cross_team.unwrap();
        assert!(c.distance_m > 0.5, "{c:?}");
        let now = ms(r.now);
        let x = r.flight.agents[0].desired.unwrap().x;
        publish(
            &r.table,
            now,
            &[("cf1", [x, 0.05, 1.0]), ("cf2", [x, -0.05, 1.0])],
        );
        let out = r.flight.tick(now, &mut r.up, &r.table);
        let reason = out.events.iter().find_map(|e| match &e.kind {
            EventKind::SafetyHold { reason } => Some(reason.clone()),
            _ => None,
        });
        assert!(
            reason
                .as_deref()
                .is_some_and(|m| m.contains("different teams")),
            "{reason:?}"
        );
        let c = r.flight.summary().cross_team.unwrap();
        assert!((c.distance_m - 0.1).abs() < 1e-9, "{c:?}");
    }

    #[test]
    fn the_reference_never_asks_for_more_than_the_shaping_limits() {
        // Perfect tracking of the reference: consecutive setpoints differ in velocity by at
        // most the acceleration limit over one tick, however the plan starts and stops.
        let mut r = Rig::new(TVC_SCENARIO);
        r.connect();
        let limits = shaping_options(&r.flight.scenario);
        let mut last: Vec<Option<Point3>> = vec![None; 2];
        let mut moved = false;
        let mut done = false;
        while !done {
            done = r.tick().done;
            assert!(r.now < 60_000);
            if r.flight.phase() != FlightPhase::Mission {
                continue;
            }
            for (i, a) in r.flight.agents.iter().enumerate() {
                if let Some(prev) = last[i] {
                    let dv = ((a.velocity.x - prev.x).powi(2)
                        + (a.velocity.y - prev.y).powi(2)
                        + (a.velocity.z - prev.z).powi(2))
                    .sqrt();
                    assert!(
                        dv <= limits.max_acceleration_mps2 * 0.01 + 1e-9,
                        "agent {i}: {dv} m/s in one tick"
                    );
                }
                let speed = a.velocity.x.hypot(a.velocity.y);
                assert!(speed <= limits.max_speed_mps + 1e-9);
                moved |= speed > 0.2;
                last[i] = Some(a.velocity);
            }
        }
        assert!(moved, "the agents flew");
        assert!(r.flight.summary().goals.iter().all(|(_, t)| t.is_some()));
    }

    #[test]
    fn perfect_tracking_reaches_every_goal_and_lands() {
        let text = SCENARIO.replace(
            "[[timeline.events]]\nt_s = 1.0\nagent = \"cf2\"\nkind = \"radio_silence\"\n",
            "",
        );
        let mut r = Rig::new(&text);
        r.connect();
        while !r.tick().done {
            assert!(r.now < 60_000, "never finished");
        }
        let s = r.flight.summary();
        assert!(s.goals.iter().all(|(_, t)| t.is_some()), "{:?}", s.goals);
        assert!(s.failures.is_empty());
        assert!(s.cooperative.unwrap().distance_m >= s.required_m);
        assert!(!s.replans.is_empty() && s.replans[0].certificate.passed);
    }

    #[test]
    fn first_interrupt_lands_in_place_second_stops_the_motors() {
        let mut r = Rig::new(SCENARIO);
        r.connect();
        while r.flight.phase() != FlightPhase::Mission {
            r.tick();
        }
        for _ in 0..50 {
            r.tick();
        }
        r.flight.interrupt();
        r.tick();
        assert_eq!(r.flight.phase(), FlightPhase::Landing);
        assert!(r.events.iter().any(|e| e.kind == EventKind::Interrupted));
        let last =
            r.up.queued
                .last()
                .map(|(_, p)| HlCommand::decode(p).unwrap());
        assert!(matches!(last, Some(HlCommand::Land2 { .. })));
        r.tick();
        r.flight.interrupt();
        let out = r.tick();
        assert!(out.done);
        assert!(r.events.iter().any(|e| e.kind == EventKind::EmergencyStop));
        let (p, repeats) = r.up.broadcasts.last().unwrap();
        assert_eq!(
            LocalizationGeneric::decode(&p[0]).unwrap(),
            LocalizationGeneric::EmergencyStop
        );
        assert_eq!(*repeats, 15);
    }

    #[test]
    fn interrupt_before_take_off_flies_nothing() {
        let mut r = Rig::new(SCENARIO);
        r.tick();
        r.flight.interrupt();
        assert!(r.tick().done);
        assert!(r.flight.summary().aborted);
        assert!(
            !r.up
                .broadcasts
                .iter()
                .any(|(p, _)| p.iter().any(|p| is_cmd(p, 8)))
        );
    }

    #[test]
    fn external_poses_are_broadcast_packed_with_ids_positions_and_attitudes() {
        use streamline_crtp::localization::{find_packed_pose, find_packed_position};
        let mut r = Rig::new(SCENARIO);
        r.tick();
        let (p, repeats) = &r.up.broadcasts[0];
        assert_eq!(*repeats, 1, "pose_repeats default");
        let cf2 = find_packed_position(&p[0], 2).unwrap().unwrap();
        assert_eq!(cf2.position, [-1.0, -0.3, 0.0]);

        let text = SCENARIO.replace(
            "[[teams]]",
            "radio = { external_pose = \"pose\" }\n\n[[teams]]",
        );
        let mut r = Rig::new(&text);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let mut pose = BodyPose::tracked(
            Vec3::new(0.5, 0.25, 1.0),
            Quaternion::new(0.0, 0.0, h, h),
            ms(0),
        );
        pose.frame = None;
        r.table.publish(PoseFrame::single("cf1", pose));
        let out = r.flight.tick(ms(0), &mut r.up, &r.table);
        assert!(out.rows.is_empty(), "no rows before take-off");
        let (p, _) = &r.up.broadcasts[0];
        let cf1 = find_packed_pose(&p[0], 1).unwrap().unwrap();
        assert_eq!(cf1.position, [0.5, 0.25, 1.0]);
        assert!(
            (f64::from(cf1.orientation[2]) - h).abs() < 2e-3,
            "{:?}",
            cf1.orientation
        );
    }

    #[test]
    fn low_ack_rate_warns_once_until_it_recovers() {
        let mut r = Rig::new(SCENARIO);
        let q = |rate| UplinkEvent::Quality {
            agent: 0,
            ack_rate: Some(rate),
        };
        let warnings = |r: &Rig| {
            r.events
                .iter()
                .filter(|e| matches!(&e.kind, EventKind::Warning { message } if message.contains("ack rate")))
                .count()
        };
        r.up.pending.push(q(0.95));
        r.tick();
        assert_eq!(warnings(&r), 0);
        r.up.pending.push(q(0.7));
        r.tick();
        r.up.pending.push(q(0.6));
        r.tick();
        assert_eq!(warnings(&r), 1, "once while it stays low");
        r.up.pending.push(q(0.99));
        r.tick();
        r.up.pending.push(q(0.5));
        r.tick();
        assert_eq!(warnings(&r), 2, "again after recovering");
    }
}
