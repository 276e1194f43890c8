//! The control loop of a flight, sans-IO: `now`, the [`Uplink`] and a [`PoseSource`] go in,
//! packets go out through the uplink and a [`TickOutput`] (records, events, fault hooks) comes
//! back. A harness steps it at 100 Hz on a virtual or a real clock; the loop cannot tell a
//! simulated fleet from real Crazyflies.
//!
//! Phases: **connecting** (every link up, all in parallel), **params** (per Crazyflie: the
//! parameter and log TOCs, through a CRC cache; the parameters a flight needs written and
//! their echoes checked; a battery log block started: [`crate::setup`]), **mocap wait** (every
//! rigid body tracked, fresh and at a rate inside the scenario's healthy band, then every body
//! at its start: [`crate::preflight`]), **take-off** (TAKEOFF_2 broadcast with the scenario's
//! command repeats), **mission** (timeline, planner, one latest-wins setpoint per agent),
//! **landing** (notify-setpoints-stop then LAND_2 to each agent, plus a repeated LAND_2
//! broadcast), **done**. Health (link, pose, tracking error, battery) and the safety monitor
//! run in all three airborne phases, each phase with its own reference and reaction
//! (`docs/user-guide.md`, "Failures in the air, phase by phase"). External positions are
//! broadcast packed from the fresh mocap poses (no older than `safety.mocap_stale_s`) in every
//! phase but the last.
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
use streamline_crtp::supervisor::SupervisorCommand;
use streamline_flow::{
    AgentId, Phase as PlanPhase, Plan, PlanInput, Planner as FlowPlanner, Point3, Shaper,
    SingularAgent, TeamAgent, TeamId, TeamInput,
};
use thiserror::Error;

use crate::config::{
    ExternalPose, FailureKind, OnBatteryWarning, OnFailure, Role, Scenario, SetpointKind, Vec2,
};
use crate::preflight::{self, Standing, StartMismatch};
use crate::rehearse::{
    Closest, PlannerChoice, RehearseError, Replan, build_planner, exclusion_radius,
    goal_line_heading, past_goal_line, planner_name, shaping_options, warning_kind,
};
use crate::separation::{LayerSummary, LayerTransition, Separation};
use crate::setup::{AgentSetup, BatteryLevel, BatteryMonitor, SetupEvent, WantedParam};
use crate::uplink::{AgentIndex, Uplink, UplinkEvent};
use streamline_crtp::Packet;
use streamline_crtp::toc::MemoryTocCache;

/// Settings of the loop that do not come from the scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightOptions {
    /// Loop period (default 10 ms, 100 Hz).
    pub tick: Duration,
    /// Give up when not every link is up by then (default 10 s).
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
    /// Give up when not every Crazyflie has its parameters set and its battery log block
    /// running by then, counted from the start of the params phase (default 10 s).
    pub params_timeout: Duration,
    /// Give up when not every rigid body is tracked at a healthy rate by then, counted from
    /// the start of the mocap-wait phase (default 5 s).
    pub mocap_timeout: Duration,
    /// Period of the battery log block, milliseconds (default 200: 5 Hz).
    pub battery_period_ms: u16,
    /// How long the battery must stay below a threshold before it counts (default 1 s).
    pub battery_hold: Duration,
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
            params_timeout: Duration::from_secs(10),
            mocap_timeout: Duration::from_secs(5),
            battery_period_ms: 200,
            battery_hold: Duration::from_secs(1),
        }
    }
}

/// The controller set, unless the scenario's `[params]` names one, when full-state setpoints
/// are streamed: Mellinger (2), which acts on their velocity and acceleration feed-forward,
/// as Crazyswarm2's default configuration does (crazyflie-firmware:
/// src/modules/src/controller/controller_mellinger.c; the PID controller's absolute-position
/// mode tracks the position only).
pub const FULL_STATE_CONTROLLER: (&str, f64) = ("stabilizer.controller", 2.0);

/// Parameters every flight sets before take-off, unless the scenario's `[params]` names them:
/// the high-level commander (take-off, land, GO_TO; deprecated in current firmware, which
/// always runs it, hence optional) and the extended Kalman filter (2), which fuses the
/// external positions (crazyflie-firmware: src/modules/src/commander.c `enHighLevel`,
/// src/modules/src/stabilizer.c `stabilizer.estimator`).
pub const FLIGHT_PARAMS: [(&str, f64); 2] = [
    ("commander.enHighLevel", 1.0),
    ("stabilizer.estimator", 2.0),
];

/// How late a Crazyflie may climb behind its take-off reference, seconds, before the tracking
/// error counts: the take-off command's delivery and the motors' spin-up.
pub const TAKEOFF_LAG_S: f64 = 0.3;

/// Drift of a failed agent from where it failed beyond which the separation layer also keeps
/// the healthy agents from where it is now, metres.
const DRIFT_M: f64 = 0.01;

/// Vertical distance below the flying altitude beyond which a failed agent's measured position
/// no longer counts for the separation layer, metres: it is falling or on the floor, clear of
/// the agents flying over it (Crazyswarm's downwash ellipsoid has a 0.3 m vertical radius per
/// Crazyflie). Where it failed still counts: the flow wraps that point whatever its height.
const BELOW_CLEAR_M: f64 = 0.6;

/// When the landing's backup broadcast land goes out, after the unicast notify-stop and land.
const LAND_BACKUP: Duration = Duration::from_millis(300);

/// How far the high-level planner's stop carries a Crazyflie past where it was told to land,
/// as a fraction of its speed times the landing duration: the largest value of the
/// 7th-order plan's start-velocity term `s - 20 s^4 + 45 s^5 - 36 s^6 + 10 s^7` (a plan from
/// a moving state back to where it began; crazyflie-firmware: src/modules/src/planner.c).
pub const LAND_OVERSHOOT: f64 = 0.227;

/// The rest-to-rest profile of the Crazyflie's high-level planner, 0 to 1 over `s` in 0..=1
/// (a 7th-order polynomial with zero velocity, acceleration and jerk at both ends;
/// crazyflie-firmware: src/modules/src/planner.c, `piecewise_plan_7th_order_no_jerk`).
fn rest_to_rest(s: f64) -> f64 {
    let s = if s.is_nan() { 0.0 } else { s.clamp(0.0, 1.0) };
    s.powi(4) * (35.0 + s * (-84.0 + s * (70.0 - 20.0 * s)))
}

/// Poses a body must have delivered before its rate counts as measured.
const MOCAP_UPDATES_MIN: u64 = 50;

/// Why a flight cannot start or go on.
#[derive(Debug, Error)]
pub enum FlightError {
    /// The planner could not be built.
    #[error(transparent)]
    Planner(#[from] RehearseError),
    /// The options do not match the scenario.
    #[error("{0}")]
    Options(String),
    /// The separation layer could not be set up from the scenario.
    #[error("separation layer: {0}")]
    Layer(#[from] streamline_flow::SafetyError),
}

/// Where the flight is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FlightPhase {
    /// Waiting for every link.
    Connecting,
    /// Parameter TOCs, parameter writes and battery log blocks.
    Params,
    /// Waiting for every rigid body at a healthy rate.
    MocapWait,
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
            FlightPhase::Params => "params",
            FlightPhase::MocapWait => "mocap_wait",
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
    /// Never connected (the scenario's `flight.missing_allowed`): on the ground, out of the
    /// plan, sent nothing.
    Missing,
}

impl AgentRole {
    /// Name for records: `cooperative`, `noncooperative`, `failed`.
    pub fn name(self) -> &'static str {
        match self {
            AgentRole::Cooperative => "cooperative",
            AgentRole::Noncooperative => "noncooperative",
            AgentRole::Failed => "failed",
            AgentRole::Missing => "missing",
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
    /// The battery stayed below its type's critical voltage: the agent is told to land.
    BatteryCritical {
        /// latest `pm.vbat`, volts
        vbat_v: f64,
    },
    /// The battery stayed below its type's warning voltage and the scenario says
    /// `on_battery_warning = "land"`.
    BatteryWarning {
        /// latest `pm.vbat`, volts
        vbat_v: f64,
    },
}

impl FailureReason {
    /// Snake-case name for records.
    pub fn name(&self) -> &'static str {
        match self {
            FailureReason::LinkLost => "link_lost",
            FailureReason::PoseStale { .. } => "pose_stale",
            FailureReason::TrackingError { .. } => "tracking_error",
            FailureReason::BatteryCritical { .. } => "battery_critical",
            FailureReason::BatteryWarning { .. } => "battery_warning",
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
    /// The separation layer started changing this agent's velocity.
    LayerOn {
        /// Change of its velocity on that tick, m/s.
        change_mps: f64,
        /// Whether some barrier condition involving it could not be kept.
        infeasible: bool,
    },
    /// The separation layer stopped changing this agent's velocity.
    LayerOff,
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
    /// An agent's parameter or log TOC is known.
    Toc {
        /// `param` or `log`
        subsystem: &'static str,
        /// entries
        count: usize,
        /// true if it came from the CRC cache
        from_cache: bool,
    },
    /// A parameter was written and its echo acknowledged the value.
    ParamSet {
        /// `group.name`
        name: String,
        /// the value echoed
        value: f64,
    },
    /// A parameter could not be set (the flight is aborted).
    ParamFailed {
        /// `group.name`
        name: String,
        /// why
        reason: String,
    },
    /// An agent's battery log block is sampling.
    BatteryLog {
        /// period, milliseconds
        period_ms: u16,
    },
    /// An agent's rigid body is tracked at a healthy rate.
    MocapReady {
        /// pose rate, Hz
        rate_hz: f64,
    },
    /// An agent never connected; the flight goes on without it (`flight.missing_allowed`).
    Missing {
        /// the connect timeout, seconds
        after_s: f64,
    },
    /// An agent's battery crossed a threshold.
    Battery {
        /// [`BatteryLevel::Warning`] or [`BatteryLevel::Critical`]
        level: BatteryLevel,
        /// latest `pm.vbat`, volts
        vbat_v: f64,
        /// the threshold crossed, volts
        threshold_v: f64,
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
    /// Agents that never connected and were left on the ground (`flight.missing_allowed`).
    pub missing: Vec<String>,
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
    /// How the flight ended (final after [`TickOutput::done`]).
    pub ending: Ending,
    /// What the separation layer did during the mission; `None` when it is off
    /// (`safety.separation_layer = false`).
    pub safety_layer: Option<LayerSummary>,
}

/// How a flight ended, most severe first when several apply: an emergency stop, an
/// interrupt, an abort before the mission, every agent failed, or none of these.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// The mission was flown and everyone landed; agents that failed were handled (at least
    /// one that flew did not fail).
    Completed,
    /// Stopped before the mission ([`FlightSummary::aborted`]), not by the operator.
    Aborted,
    /// The operator interrupted the flight once ([`Flight::interrupt`]): everyone landed in
    /// place, or nothing had taken off.
    Interrupted,
    /// A second interrupt: the emergency stop was sent, motors off.
    EmergencyStop,
    /// Every agent that flew was declared failed.
    AllFailed,
}

impl Ending {
    /// Name for records: `completed`, `aborted`, `interrupted`, `emergency_stop`,
    /// `all_failed`.
    pub fn name(self) -> &'static str {
        match self {
            Ending::Completed => "completed",
            Ending::Aborted => "aborted",
            Ending::Interrupted => "interrupted",
            Ending::EmergencyStop => "emergency_stop",
            Ending::AllFailed => "all_failed",
        }
    }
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
    /// where it stood when the take-off was sent: the take-off reference climbs from there
    takeoff_from: Option<Point3>,
    /// where it was when the landing was sent, and the velocity of the last setpoint it was
    /// sent (m/s, world frame): the landing stops it from there
    land_from: Option<(Point3, Point3)>,
    /// velocity of the last setpoint streamed to it, m/s, world frame
    sent_velocity: Point3,
}

/// Per agent: readiness and health beyond the pose and the link.
#[derive(Debug, Clone)]
struct Health {
    setup: AgentSetup,
    /// what went wrong in the setup, for the abort reason
    setup_error: Option<String>,
    battery: BatteryMonitor,
    warning_v: f64,
    critical_v: f64,
    /// battery level acted on (failing the agent) so far
    battery_acted: BatteryLevel,
    /// warned that the mean unicast latency is above the maximum (until it recovers)
    latency_high: bool,
    /// warned that the mocap rate is above the maximum (until it recovers)
    mocap_high: bool,
}

/// Time spent in the planner, measured on a clock the harness hands in
/// ([`Flight::profile_planner`]); never part of the records, which stay deterministic.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlannerProfile {
    /// Planner ticks measured.
    pub ticks: u64,
    /// Total time in `Planner::tick`, seconds on the profiling clock.
    pub busy_s: f64,
    /// Longest single planner tick, seconds.
    pub max_s: f64,
}

/// The control loop of one flight.
pub struct Flight {
    /// Profiling clock and what it measured (off unless the harness asks).
    profiler: Option<(std::sync::Arc<dyn streamline_core::Clock>, PlannerProfile)>,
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
    /// Why the safety monitor holds, for the abort reason of a hold during take-off.
    hold_reason: Option<String>,
    /// When the take-off was sent.
    takeoff_at: Option<Timestamp>,
    /// When the landing phase ends (later when a lost link makes the land go out again).
    land_until: Timestamp,
    /// Warned of a separation or geofence breach during the landing (once per landing).
    landing_warned: bool,
    /// When the previous tick ran.
    last_tick: Option<Timestamp>,
    /// This tick came late (see [`Flight::tick`]): no pose counts as stale on it.
    late: bool,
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
    health: Vec<Health>,
    downlinks: Vec<(AgentIndex, Packet)>,
    param_cache: MemoryTocCache,
    log_cache: MemoryTocCache,
    /// When the references were last advanced.
    last_shaped: Option<Timestamp>,
    /// The separation layer between the references and the setpoints (off: `None`).
    separation: Option<Separation>,
    /// Per team, the last replan: tick, flow agents, certificate passed (see
    /// [`Flight::plan_tick`]).
    last_replan: Vec<Option<(u64, usize, bool)>>,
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
                takeoff_from: None,
                land_from: None,
                sent_velocity: Point3::new(0.0, 0.0, 0.0),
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
            missing: Vec::new(),
            warnings: BTreeMap::new(),
            safety_holds: 0,
            required_m: scenario.safety().separation_bound_m(),
            min_separation_m: scenario.safety().min_separation_m,
            aborted: false,
            ending: Ending::Completed,
            safety_layer: None,
        };
        let controller =
            (scenario.radio().setpoint == SetpointKind::FullState).then_some(FULL_STATE_CONTROLLER);
        let mut wanted: Vec<WantedParam> = FLIGHT_PARAMS
            .iter()
            .chain(controller.iter())
            .filter(|(n, _)| !scenario.params().iter().any(|(m, _)| m == n))
            .map(|(n, v)| WantedParam {
                name: (*n).to_string(),
                value: *v,
                required: false,
            })
            .collect();
        wanted.extend(scenario.params().iter().map(|(n, v)| WantedParam {
            name: n.clone(),
            value: *v,
            required: true,
        }));
        let hold = options.battery_hold.as_secs_f64();
        let health = scenario
            .agents()
            .iter()
            .map(|a| {
                let t = scenario
                    .fleet()
                    .get(&a.id)
                    .and_then(|c| scenario.fleet().type_of(c));
                // Validation guarantees a type; without one, no threshold fires.
                let (warning_v, critical_v) =
                    t.map_or((0.0, 0.0), |t| (t.battery_warning_v, t.battery_critical_v));
                Health {
                    setup: AgentSetup::new(wanted.clone(), options.battery_period_ms),
                    setup_error: None,
                    battery: BatteryMonitor::new(warning_v, critical_v, hold),
                    warning_v,
                    critical_v,
                    battery_acted: BatteryLevel::Ok,
                    latency_high: false,
                    mocap_high: false,
                }
            })
            .collect();
        Ok(Flight {
            health,
            downlinks: Vec::new(),
            param_cache: MemoryTocCache::new(),
            log_cache: MemoryTocCache::new(),
            radius: exclusion_radius(scenario.mode()),
            fired: vec![false; scenario.timeline().events.len()],
            team_agents: vec![Vec::new(); scenario.teams().len()],
            scenario: scenario.clone(),
            options,
            planner,
            plan,
            profiler: None,
            phase: FlightPhase::Connecting,
            agents,
            bodies,
            start: None,
            phase_since: Timestamp::ZERO,
            mission_start: None,
            all_arrived_at: None,
            hold_since: None,
            hold_reason: None,
            takeoff_at: None,
            land_until: Timestamp::ZERO,
            landing_warned: false,
            last_tick: None,
            late: false,
            next_pose_broadcast: Timestamp::ZERO,
            events_in: Vec::new(),
            summary,
            interrupts: (0, 0),
            land_broadcast: false,
            last_shaped: None,
            separation: Separation::new(scenario)?,
            last_replan: vec![None; scenario.teams().len()],
        })
    }

    /// Measure the time of every planner tick on `clock` (a monotonic clock in the binary's
    /// `--profile`): for planner cost figures, outside the records.
    pub fn profile_planner(&mut self, clock: std::sync::Arc<dyn streamline_core::Clock>) {
        self.profiler = Some((clock, PlannerProfile::default()));
    }

    /// What [`Flight::profile_planner`] measured so far, if profiling is on.
    pub fn planner_profile(&self) -> Option<PlannerProfile> {
        self.profiler.as_ref().map(|(_, p)| *p)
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
        s.safety_layer = self.separation.as_ref().map(Separation::summary);
        s.goals = self
            .scenario
            .agents()
            .iter()
            .zip(&self.agents)
            .filter(|(a, _)| a.role == Role::Cooperative)
            .map(|(a, st)| (a.id.clone(), st.reached))
            .collect();
        s.ending = self.ending();
        s
    }

    fn ending(&self) -> Ending {
        // Interrupts handled so far: the second is the emergency stop.
        let handled = self.interrupts.1;
        let mut flew = self.agents.iter().filter(|a| a.role != AgentRole::Missing);
        let all_failed = flew.clone().count() > 0 && flew.all(|a| a.role == AgentRole::Failed);
        if handled >= 2 {
            Ending::EmergencyStop
        } else if handled == 1 {
            Ending::Interrupted
        } else if self.summary.aborted {
            Ending::Aborted
        } else if all_failed {
            Ending::AllFailed
        } else {
            Ending::Completed
        }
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
        // A tick more than two periods after the last one: the station itself was held up
        // (a starved process), and so, likely, was whatever feeds its pose table.
        self.late = self
            .last_tick
            .is_some_and(|t| now.saturating_since(t) > self.options.tick * 2);
        self.last_tick = Some(now);
        self.summary.duration_s = t_s;
        if self.phase == FlightPhase::Done {
            out.done = true;
            return out;
        }
        self.link_events(&mut out, t_s, uplink);
        self.setup_tick(now, t_s, uplink, &mut out);
        let fresh = self.read_poses(now, poses);
        if self.phase >= FlightPhase::TakingOff {
            self.mocap_rates(&mut out, now, t_s, poses);
        }
        if self.interrupts.0 > self.interrupts.1 {
            self.interrupts.1 = self.interrupts.0;
            if self.interrupts.0 >= 2 {
                // Both forms: the localization stop is what firmware before protocol 12
                // knows; from 12 on the supervisor port carries it (crazyflie-firmware:
                // src/modules/src/crtp_supervisor.c), and each firmware ignores the other.
                let stops = [
                    LocalizationGeneric::EmergencyStop.encode(),
                    SupervisorCommand::EmergencyStop.encode(),
                ];
                uplink.broadcast(&stops, self.repeats());
                for i in 0..self.agents.len() {
                    for stop in stops {
                        let _ = uplink.queue(i, stop);
                    }
                }
                self.event(&mut out, t_s, None, EventKind::EmergencyStop);
                self.enter(&mut out, now, t_s, FlightPhase::Done);
                out.done = true;
                return out;
            }
            self.event(&mut out, t_s, None, EventKind::Interrupted);
            match self.phase {
                FlightPhase::Connecting | FlightPhase::Params | FlightPhase::MocapWait => {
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
                if self.agents.iter().all(|a| a.connected) {
                    self.enter(&mut out, now, t_s, FlightPhase::Params);
                } else if now.saturating_since(self.phase_since) > self.options.connect_timeout {
                    let missing: Vec<usize> = (0..self.agents.len())
                        .filter(|i| !self.agents[*i].connected)
                        .collect();
                    let allowed = self.scenario.flight().missing_allowed as usize;
                    if missing.len() <= allowed && missing.len() < self.agents.len() {
                        for &i in &missing {
                            self.agents[i].role = AgentRole::Missing;
                            self.summary.missing.push(self.agent_id(i).to_string());
                            let kind = EventKind::Missing {
                                after_s: self.options.connect_timeout.as_secs_f64(),
                            };
                            self.event(&mut out, t_s, Some(i), kind);
                        }
                        self.enter(&mut out, now, t_s, FlightPhase::Params);
                    } else {
                        let ids: Vec<&str> = missing.iter().map(|&i| self.agent_id(i)).collect();
                        let reason = format!(
                            "not connected after {:.1} s: {} ({} may be missing)",
                            self.options.connect_timeout.as_secs_f64(),
                            ids.join(", "),
                            allowed
                        );
                        self.abort(&mut out, now, t_s, reason);
                    }
                }
            }
            FlightPhase::Params => self.params_phase(now, t_s, &mut out),
            FlightPhase::MocapWait => self.mocap_wait(now, t_s, &fresh, poses, uplink, &mut out),
            FlightPhase::TakingOff => self.taking_off(now, t_s, uplink, &mut out),
            FlightPhase::Mission => self.mission(now, t_s, uplink, &mut out),
            FlightPhase::Landing => self.landing(now, t_s, uplink, &mut out),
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

    fn abort(&mut self, out: &mut TickOutput, now: Timestamp, t_s: f64, reason: String) {
        self.summary.aborted = true;
        self.event(out, t_s, None, EventKind::Aborted { reason });
        self.enter(out, now, t_s, FlightPhase::Done);
    }

    fn agent_id(&self, i: AgentIndex) -> &str {
        self.scenario.agents().get(i).map_or("?", |a| a.id.as_str())
    }

    fn queue_all<U: Uplink + ?Sized>(
        uplink: &mut U,
        i: AgentIndex,
        packets: Vec<Packet>,
        t_s: f64,
        out: &mut TickOutput,
    ) {
        for p in packets {
            // A refused request is sent again by its client's retry.
            if let Err(e) = uplink.queue(i, p) {
                out.events.push(FlightEvent {
                    t_s,
                    agent: Some(i),
                    kind: EventKind::Warning {
                        message: format!("setup: {e}"),
                    },
                });
            }
        }
    }

    /// Start each agent's setup once its link is up, feed it its downlink packets and its
    /// deadlines, and turn what it reports into events and battery levels.
    fn setup_tick<U: Uplink + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        for i in 0..self.health.len() {
            let connected = self.agents.get(i).is_some_and(|a| a.connected);
            if connected && !self.health[i].setup.started() && self.phase < FlightPhase::TakingOff {
                let send = self.health[i].setup.start(now);
                Self::queue_all(uplink, i, send, t_s, out);
            }
        }
        let downlinks = std::mem::take(&mut self.downlinks);
        for (i, p) in &downlinks {
            if let Some(h) = self.health.get_mut(*i) {
                let send = h
                    .setup
                    .handle(p, now, &mut self.param_cache, &mut self.log_cache);
                Self::queue_all(uplink, *i, send, t_s, out);
            }
        }
        self.downlinks = downlinks;
        self.downlinks.clear();
        let mut events = Vec::new();
        for i in 0..self.health.len() {
            let send = self.health[i].setup.poll(now);
            Self::queue_all(uplink, i, send, t_s, out);
            events.clear();
            self.health[i].setup.drain_events(&mut events);
            for e in events.drain(..) {
                self.setup_event(i, e, t_s, out);
            }
        }
    }

    fn setup_event(&mut self, i: AgentIndex, e: SetupEvent, t_s: f64, out: &mut TickOutput) {
        let kind = match e {
            SetupEvent::Toc {
                subsystem,
                count,
                from_cache,
            } => EventKind::Toc {
                subsystem: subsystem.name(),
                count,
                from_cache,
            },
            SetupEvent::ParamSet { name, value } => EventKind::ParamSet { name, value },
            SetupEvent::ParamSkipped { name } => EventKind::Warning {
                message: format!(
                    "{}: parameter {name} is not in its TOC; not set",
                    self.agent_id(i)
                ),
            },
            SetupEvent::ParamFailed { name, reason } => {
                self.health[i].setup_error = Some(format!("parameter {name}: {reason}"));
                EventKind::ParamFailed { name, reason }
            }
            SetupEvent::LogStarted { period_ms } => EventKind::BatteryLog { period_ms },
            SetupEvent::Failed { reason } => {
                self.health[i].setup_error = Some(reason.clone());
                EventKind::Warning {
                    message: format!("{}: {reason}", self.agent_id(i)),
                }
            }
            SetupEvent::Battery { vbat_v, .. } => {
                let h = &mut self.health[i];
                let Some(level) = h.battery.sample(t_s, vbat_v) else {
                    return;
                };
                let threshold_v = if level == BatteryLevel::Critical {
                    h.critical_v
                } else {
                    h.warning_v
                };
                EventKind::Battery {
                    level,
                    vbat_v,
                    threshold_v,
                }
            }
        };
        self.event(out, t_s, Some(i), kind);
    }

    /// The battery level that makes agent `i` unfit to fly, if any: critical always, warning
    /// when the scenario says to land on it.
    fn battery_unfit(&self, i: AgentIndex) -> Option<FailureReason> {
        let h = self.health.get(i)?;
        let vbat_v = h.battery.last_v().unwrap_or(f64::NAN);
        match h.battery.level() {
            BatteryLevel::Critical => Some(FailureReason::BatteryCritical { vbat_v }),
            BatteryLevel::Warning
                if self.scenario.safety().on_battery_warning == OnBatteryWarning::Land =>
            {
                Some(FailureReason::BatteryWarning { vbat_v })
            }
            _ => None,
        }
    }

    /// Nobody flies on a battery that is already too low.
    fn battery_before_take_off(&mut self, now: Timestamp, t_s: f64, out: &mut TickOutput) -> bool {
        let low: Vec<String> = (0..self.agents.len())
            .filter_map(|i| {
                self.battery_unfit(i).map(|r| {
                    format!(
                        "{} ({}, {:.2} V)",
                        self.agent_id(i),
                        r.name(),
                        self.health[i].battery.last_v().unwrap_or(f64::NAN)
                    )
                })
            })
            .collect();
        if low.is_empty() {
            return false;
        }
        let reason = format!("battery too low to take off: {}", low.join(", "));
        self.abort(out, now, t_s, reason);
        true
    }

    /// Agent `i` is configured, or missing (nothing to configure).
    fn ready(&self, i: AgentIndex) -> bool {
        self.agents
            .get(i)
            .is_some_and(|a| a.role == AgentRole::Missing)
            || self.health.get(i).is_some_and(|h| h.setup.ready())
    }

    fn params_phase(&mut self, now: Timestamp, t_s: f64, out: &mut TickOutput) {
        if self.battery_before_take_off(now, t_s, out) {
            return;
        }
        let failed: Vec<String> = self
            .health
            .iter()
            .enumerate()
            .filter(|(_, h)| h.setup.failed())
            .map(|(i, h)| {
                format!(
                    "{}: {}",
                    self.agent_id(i),
                    h.setup_error.as_deref().unwrap_or("setup failed")
                )
            })
            .collect();
        if !failed.is_empty() {
            let reason = format!("cannot configure: {}", failed.join("; "));
            self.abort(out, now, t_s, reason);
        } else if (0..self.health.len()).all(|i| self.ready(i)) {
            self.enter(out, now, t_s, FlightPhase::MocapWait);
        } else if now.saturating_since(self.phase_since) > self.options.params_timeout {
            let missing: Vec<&str> = (0..self.health.len())
                .filter(|i| !self.ready(*i))
                .map(|i| self.agent_id(i))
                .collect();
            let reason = format!(
                "parameters or battery log not ready after {:.1} s: {}",
                self.options.params_timeout.as_secs_f64(),
                missing.join(", ")
            );
            self.abort(out, now, t_s, reason);
        }
    }

    /// Whether body `i` is tracked, fresh and inside the healthy rate band; else why not.
    fn mocap_health<P: PoseSource + ?Sized>(
        &self,
        i: AgentIndex,
        fresh: bool,
        now: Timestamp,
        poses: &P,
    ) -> Result<f64, String> {
        let body = self.bodies.get(i).map_or("?", String::as_str);
        let safety = self.scenario.safety();
        let Some(st) = poses.stats(body, now) else {
            return Err(format!("{body}: never seen"));
        };
        if !fresh {
            return Err(format!(
                "{body}: no fresh tracked pose (latest {:.2} s old)",
                st.staleness.as_secs_f64()
            ));
        }
        if st.updates < MOCAP_UPDATES_MIN {
            return Err(format!("{body}: only {} poses so far", st.updates));
        }
        if st.rate_hz < safety.mocap_rate_min_hz || st.rate_hz > safety.mocap_rate_max_hz {
            return Err(format!(
                "{body}: {:.0} Hz outside {:.0}-{:.0} Hz",
                st.rate_hz, safety.mocap_rate_min_hz, safety.mocap_rate_max_hz
            ));
        }
        Ok(st.rate_hz)
    }

    fn mocap_wait<U: Uplink + ?Sized, P: PoseSource + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        fresh: &[bool],
        poses: &P,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        if self.battery_before_take_off(now, t_s, out) {
            return;
        }
        let health: Vec<Result<f64, String>> = (0..self.agents.len())
            .map(|i| {
                if self.agents[i].role == AgentRole::Missing {
                    return Ok(f64::NAN);
                }
                self.mocap_health(i, fresh.get(i).copied().unwrap_or(false), now, poses)
            })
            .collect();
        if health.iter().all(Result::is_ok) {
            for (i, h) in health.iter().enumerate() {
                if let Some(rate_hz) = h.as_ref().ok().filter(|r| r.is_finite()) {
                    self.event(
                        out,
                        t_s,
                        Some(i),
                        EventKind::MocapReady { rate_hz: *rate_hz },
                    );
                }
            }
            if let Err(e) = self.starts_check() {
                // Nothing was sent but external positions: no motor has spun.
                let reason = format!("not standing where the scenario starts them: {e}");
                self.abort(out, now, t_s, reason);
                return;
            }
            self.take_off(now, t_s, uplink, out);
        } else if now.saturating_since(self.phase_since) > self.options.mocap_timeout {
            let why: Vec<String> = health.into_iter().filter_map(Result::err).collect();
            let reason = format!(
                "motion capture not healthy after {:.1} s: {}",
                self.options.mocap_timeout.as_secs_f64(),
                why.join("; ")
            );
            self.abort(out, now, t_s, reason);
        }
    }

    /// Every agent that is to fly stands at its scenario start, and no two bodies are one
    /// ([`preflight::check_starts`], with `flight.start_tolerance_m` and `2 mu`).
    fn starts_check(&self) -> Result<(), StartMismatch> {
        let standing: Vec<Standing> = self
            .scenario
            .agents()
            .iter()
            .zip(&self.agents)
            .zip(&self.bodies)
            .filter(|((_, st), _)| st.role != AgentRole::Missing)
            .map(|((a, st), body)| Standing {
                id: a.id.clone(),
                rigid_body: body.clone(),
                start: [a.start.x, a.start.y],
                at: st.measured.map_or([f64::NAN; 3], arr),
            })
            .collect();
        preflight::check_starts(
            &standing,
            self.scenario.flight().start_tolerance_m,
            2.0 * self.scenario.safety().mu_m,
        )
    }

    fn take_off<U: Uplink + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        let f = *self.scenario.flight();
        let cmd = HlCommand::takeoff(f.altitude_m as f32, f.takeoff_duration_s as f32, 0, None);
        let missing = self.agents.iter().any(|a| a.role == AgentRole::Missing);
        if missing {
            // A Crazyflie that did not connect may still hear broadcasts: take off one by one.
            for i in 0..self.agents.len() {
                if self.agents[i].role != AgentRole::Missing {
                    Self::queue_all(uplink, i, vec![cmd.encode()], t_s, out);
                }
            }
        } else {
            uplink.broadcast(&[cmd.encode()], self.repeats());
        }
        for (i, a) in self.scenario.agents().iter().enumerate() {
            let st = &mut self.agents[i];
            if st.role != AgentRole::Missing {
                st.desired = Some(p3(a.start, f.altitude_m));
                st.takeoff_from = Some(st.measured.unwrap_or_else(|| p3(a.start, 0.0)));
            }
        }
        self.takeoff_at = Some(now);
        self.enter(out, now, t_s, FlightPhase::TakingOff);
    }

    /// Land every flying agent whose battery is too low; it becomes singular where it is.
    fn battery_health<U: Uplink + ?Sized>(
        &mut self,
        t_s: f64,
        mt: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        for i in 0..self.agents.len() {
            if matches!(self.agents[i].role, AgentRole::Failed | AgentRole::Missing) {
                continue;
            }
            let level = self.health[i].battery.level();
            if level <= self.health[i].battery_acted {
                continue;
            }
            if let Some(reason) = self.battery_unfit(i) {
                self.health[i].battery_acted = level;
                self.fail_with(i, reason, OnFailure::Land, t_s, mt, uplink, out);
            }
        }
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
                        let low = *rate < min
                            && !matches!(a.role, AgentRole::Failed | AgentRole::Missing);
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
                UplinkEvent::Downlink { agent, packet } => {
                    self.downlinks.push((*agent, *packet));
                }
                UplinkEvent::Latency { agent, mean_s } => {
                    let max = self.scenario.safety().unicast_latency_max_s;
                    let id = self.agent_id(*agent).to_string();
                    let failed = self
                        .agents
                        .get(*agent)
                        .is_none_or(|a| matches!(a.role, AgentRole::Failed | AgentRole::Missing));
                    if let Some(h) = self.health.get_mut(*agent) {
                        let high = *mean_s > max && !failed;
                        if high && !h.latency_high {
                            out.events.push(FlightEvent {
                                t_s,
                                agent: Some(*agent),
                                kind: EventKind::Warning {
                                    message: format!(
                                        "{id}: unicast latency {:.1} ms above {:.1} ms",
                                        mean_s * 1e3,
                                        max * 1e3
                                    ),
                                },
                            });
                        }
                        h.latency_high = high;
                    }
                }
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
        let max = self.scenario.safety().mocap_rate_max_hz;
        for (i, (a, body)) in self.agents.iter_mut().zip(&self.bodies).enumerate() {
            let Some(st) = poses.stats(body, now) else {
                continue;
            };
            // The rate needs a window of poses to mean anything.
            if st.updates < 50 || matches!(a.role, AgentRole::Failed | AgentRole::Missing) {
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
            let Some(h) = self.health.get_mut(i) else {
                continue;
            };
            let high = st.rate_hz > max;
            if high && !h.mocap_high {
                out.events.push(FlightEvent {
                    t_s,
                    agent: Some(i),
                    kind: EventKind::Warning {
                        message: format!(
                            "{body}: mocap rate {:.0} Hz above {max:.0} Hz",
                            st.rate_hz
                        ),
                    },
                });
            }
            h.mocap_high = high;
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
        let stale = self.scenario.safety().mocap_stale_s;
        let items: Vec<(u8, [f32; 3], [f32; 4])> = self
            .agents
            .iter()
            .zip(&self.options.packed_ids)
            // A stale pose sent as a measurement would hold the Crazyflie's estimate where the
            // mocap last saw it, whatever it does since: send nothing and let it dead-reckon.
            .filter(|(a, _)| a.pose_age_s <= stale)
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

        self.health_checks(now, t_s, mt, uplink, out);
        self.battery_health(t_s, mt, uplink, out);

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
            self.shape(now, t_s, out);
        }

        self.stream_setpoints(t_s, uplink, out);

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
    /// than a Crazyflie can follow. Then the separation layer (`crate::separation`) keeps the
    /// references apart.
    fn shape(&mut self, now: Timestamp, t_s: f64, out: &mut TickOutput) {
        let dt = self
            .last_shaped
            .map_or(0.0, |t| seconds(now.saturating_since(t)));
        self.last_shaped = Some(now);
        if let Some(sep) = self.separation.as_mut() {
            sep.begin();
        }
        for (i, a) in self.agents.iter_mut().enumerate() {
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
            let before = a.shaper.reference();
            let r = a.shaper.step(p, v, dt);
            a.desired = Some(r.position);
            a.velocity = r.velocity;
            a.acceleration = r.acceleration;
            if let Some(sep) = self.separation.as_mut() {
                match (a.role, before) {
                    (AgentRole::Cooperative, Some(b)) => sep.cooperative(i, b, r.velocity),
                    (AgentRole::Noncooperative, _) => {
                        sep.uncontrolled(i, a.measured.unwrap_or(r.position), r.velocity);
                    }
                    _ => {}
                }
            }
        }
        let Some(sep) = self.separation.as_mut() else {
            return;
        };
        // A failed agent's zone is where the field put it (where it failed) and, while it is
        // still up among the others, where it is now: it may drift or fall away from that
        // point. Once it is far below the flying altitude, the agents fly over it.
        let low = self.scenario.flight().altitude_m - BELOW_CLEAR_M;
        for (i, a) in self.agents.iter().enumerate() {
            if a.role != AgentRole::Failed {
                continue;
            }
            if let Some(p) = a.failed_at {
                sep.uncontrolled(i, p, Point3::new(0.0, 0.0, 0.0));
            }
            if let Some(m) = a.measured
                && m.z > low
                && a.failed_at
                    .is_none_or(|p| (p.xy() - m.xy()).norm() > DRIFT_M)
            {
                sep.uncontrolled(i, m, Point3::new(0.0, 0.0, 0.0));
            }
        }
        let agents = &mut self.agents;
        let events = &mut out.events;
        let applied = sep.apply(
            dt,
            |i, r| {
                if let Some(a) = agents.get_mut(i) {
                    a.desired = Some(r.position);
                    a.velocity = r.velocity;
                    a.acceleration = r.acceleration;
                    a.shaper.reset(r.position, r.velocity);
                }
            },
            |tr| {
                let (agent, kind) = match tr {
                    LayerTransition::On {
                        agent,
                        change_mps,
                        infeasible,
                    } => (
                        agent,
                        EventKind::LayerOn {
                            change_mps,
                            infeasible,
                        },
                    ),
                    LayerTransition::Off { agent } => (agent, EventKind::LayerOff),
                };
                events.push(FlightEvent {
                    t_s,
                    agent: Some(agent),
                    kind,
                });
            },
        );
        if let Err(e) = applied {
            // Only non-finite input gets here; the references stay as the filter made them.
            out.events.push(FlightEvent {
                t_s,
                agent: None,
                kind: EventKind::Warning {
                    message: format!("separation layer skipped a tick: {e}"),
                },
            });
        }
    }

    /// Why healthy cooperative agent `i` counts as failed now, if it does: a lost link, a
    /// stale pose, or a tracking error against the reference of the phase (the take-off
    /// climb, the mission's setpoint, or, landing, the point it descends over).
    fn unhealthy(&self, i: AgentIndex, now: Timestamp) -> Option<FailureReason> {
        let safety = self.scenario.safety();
        let a = self.agents.get(i)?;
        if a.role != AgentRole::Cooperative {
            return None;
        }
        if a.lost {
            return Some(FailureReason::LinkLost);
        }
        // After a late tick the pose table may still be catching up: the next tick decides.
        if a.pose_age_s > safety.mocap_stale_s && !self.late {
            return Some(FailureReason::PoseStale {
                age_s: a.pose_age_s,
            });
        }
        let error_m = match self.phase {
            FlightPhase::TakingOff => self.takeoff_error(i, now),
            // Horizontal only: the descent's timing depends on which land command got there
            // first (the unicast one or the backup broadcast), its course does not.
            FlightPhase::Landing => self.landing_error(i),
            _ => a.desired.zip(a.measured).map(|(d, m)| dist3(d, m)),
        }?;
        (error_m > safety.tracking_error_limit_m)
            .then_some(FailureReason::TrackingError { error_m })
    }

    /// Fail (and tell, as `safety.on_failure` says) every healthy cooperative agent that
    /// [`Flight::unhealthy`] finds failed.
    fn health_checks<U: Uplink + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        mt: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        for i in 0..self.agents.len() {
            if let Some(reason) = self.unhealthy(i, now) {
                self.fail(i, reason, t_s, mt, uplink, out);
            }
        }
    }

    /// One latest-wins setpoint per agent still flying for us.
    fn stream_setpoints<U: Uplink + ?Sized>(
        &mut self,
        t_s: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        for i in 0..self.agents.len() {
            let a = &self.agents[i];
            if matches!(a.role, AgentRole::Failed | AgentRole::Missing) {
                continue;
            }
            if let Some(d) = a.desired {
                let packet = self.setpoint(d, a.velocity, a.acceleration);
                self.agents[i].sent_velocity = self.agents[i].velocity;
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
    }

    /// Horizontal distance of landing agent `i` from the course its landing can take, metres:
    /// the segment from where it was when the landing was sent, along the velocity it was
    /// last sent, as far as the high-level planner's stop takes it ([`LAND_OVERSHOOT`] of
    /// speed times landing duration) after [`LAND_BACKUP`] at that speed (the backup
    /// broadcast land plans the stop again from where it is then).
    fn landing_error(&self, i: AgentIndex) -> Option<f64> {
        let a = self.agents.get(i)?;
        let ((p0, v), m) = (a.land_from?, a.measured?);
        let reach =
            seconds(LAND_BACKUP) + LAND_OVERSHOOT * self.scenario.flight().landing_duration_s;
        let (dx, dy) = (v.x * reach, v.y * reach);
        let len2 = dx * dx + dy * dy;
        let s = if len2 > 0.0 {
            (((m.x - p0.x) * dx + (m.y - p0.y) * dy) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        Some((m.x - p0.x - s * dx).hypot(m.y - p0.y - s * dy))
    }

    /// Time the take-off manoeuvre and its settling take.
    fn climb(&self) -> Duration {
        secs(self.scenario.flight().takeoff_duration_s) + self.options.settle
    }

    /// Mission time at `now`, seconds: since the mission started, or (before it, and when it
    /// never started) since it would have, negative during the take-off.
    fn mission_time(&self, now: Timestamp) -> f64 {
        let start = match (self.mission_start, self.takeoff_at) {
            (Some(m), _) => m,
            (None, Some(t)) => t.saturating_add(self.climb()),
            (None, None) => return 0.0,
        };
        if now >= start {
            seconds(now.saturating_since(start))
        } else {
            -seconds(start.saturating_since(now))
        }
    }

    /// Where agent `i`'s take-off reference is at `now`: straight up from where it stood,
    /// to the altitude over `flight.takeoff_duration_s`, on the high-level commander's
    /// rest-to-rest profile.
    #[cfg(test)]
    fn takeoff_reference(&self, i: AgentIndex, now: Timestamp) -> Option<Point3> {
        let from = self.agents.get(i)?.takeoff_from?;
        let tau = seconds(now.saturating_since(self.takeoff_at?));
        Some(Point3::new(
            from.x,
            from.y,
            self.takeoff_height(from.z, tau),
        ))
    }

    fn takeoff_height(&self, z0: f64, tau: f64) -> f64 {
        let f = self.scenario.flight();
        let s = if f.takeoff_duration_s > 0.0 {
            tau / f.takeoff_duration_s
        } else {
            1.0
        };
        z0 + (f.altitude_m - z0) * rest_to_rest(s)
    }

    /// Distance of agent `i`'s measured position from its take-off reference, metres: the
    /// horizontal distance from where it stood, and the vertical distance from the part of
    /// the climb the reference covered in the last [`TAKEOFF_LAG_S`] (a Crazyflie starts
    /// late: the command's delivery and its motors' spin-up).
    fn takeoff_error(&self, i: AgentIndex, now: Timestamp) -> Option<f64> {
        let a = self.agents.get(i)?;
        let (from, m) = (a.takeoff_from?, a.measured?);
        let tau = seconds(now.saturating_since(self.takeoff_at?));
        let (z1, z2) = (
            self.takeoff_height(from.z, tau - TAKEOFF_LAG_S),
            self.takeoff_height(from.z, tau),
        );
        let (lo, hi) = (z1.min(z2), z1.max(z2));
        let dz = (lo - m.z).max(m.z - hi).max(0.0);
        Some(dist_xy(m, from).hypot(dz))
    }

    /// End the flight before its mission with everyone airborne: land them all.
    fn abort_airborne<U: Uplink + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        reason: String,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        self.summary.aborted = true;
        self.event(out, t_s, None, EventKind::Aborted { reason });
        self.hold(now);
        self.land(now, t_s, uplink, out);
    }

    /// The take-off: every airborne check of the mission, with the take-off as the reference.
    /// An agent that fails lands or hovers (`safety.on_failure`) and the others go on climbing
    /// to their take-off point; a breach of the safety monitor holds everyone, then lands them.
    /// The mission starts once the climb has settled, if the rest may fly.
    fn taking_off<U: Uplink + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        let mt = self.mission_time(now);
        self.health_checks(now, t_s, mt, uplink, out);
        self.battery_health(t_s, mt, uplink, out);
        let none_left = !self.agents.iter().any(|a| a.role == AgentRole::Cooperative);
        if self.hold_since.is_none() && !self.summary.failures.is_empty() && none_left {
            // Nobody left to fly the mission: land them now rather than after the climb.
            let why = self.unfit_for_mission().unwrap_or_default();
            self.abort_airborne(now, t_s, why, uplink, out);
            return;
        }
        self.monitor(now, t_s, out);
        if let Some(since) = self.hold_since {
            // Held where they are: streamed setpoints take over from the take-off.
            self.stream_setpoints(t_s, uplink, out);
            if now.saturating_since(since) >= self.options.hold {
                let why = self.hold_reason.clone().unwrap_or_default();
                let reason = format!("safety hold during take-off: {why}; everyone lands");
                self.abort_airborne(now, t_s, reason, uplink, out);
            }
            return;
        }
        if now.saturating_since(self.phase_since) >= self.climb() {
            if !self.summary.failures.is_empty() {
                if let Some(why) = self.unfit_for_mission() {
                    self.abort_airborne(now, t_s, why, uplink, out);
                    return;
                }
            }
            self.mission_start = Some(now);
            self.summary.mission_start_s = Some(t_s);
            self.enter(out, now, t_s, FlightPhase::Mission);
            self.mission(now, t_s, uplink, out);
        }
    }

    /// Why the agents left after failures during the take-off may not fly the mission: no
    /// healthy cooperative agent, two healthy agents closer than the minimum separation, or
    /// a healthy cooperative agent inside a failed one's exclusion circle.
    fn unfit_for_mission(&self) -> Option<String> {
        let failed: Vec<String> = self
            .summary
            .failures
            .iter()
            .map(|(id, _, why)| format!("{id} ({why})"))
            .collect();
        let failed = failed.join(", ");
        let ids = self.scenario.agents();
        let healthy: Vec<(usize, Point3)> = (0..self.agents.len())
            .filter(|&i| self.agents[i].role == AgentRole::Cooperative)
            .filter_map(|i| self.agents[i].measured.map(|m| (i, m)))
            .collect();
        if healthy.is_empty() {
            return Some(format!(
                "no cooperative agent left healthy after failures during take-off: {failed}; \
                 everyone lands"
            ));
        }
        let min = self.summary.min_separation_m;
        for (k, &(i, pi)) in healthy.iter().enumerate() {
            for &(j, pj) in &healthy[k + 1..] {
                let d = dist_xy(pi, pj);
                if d < min {
                    return Some(format!(
                        "after failures during take-off ({failed}), {} and {} are {d:.3} m \
                         apart (minimum {min:.3} m); everyone lands",
                        ids[i].id, ids[j].id
                    ));
                }
            }
            for (j, a) in self.agents.iter().enumerate() {
                if let (AgentRole::Failed, Some(f)) = (a.role, a.failed_at) {
                    let d = dist_xy(pi, f);
                    if d < self.radius {
                        return Some(format!(
                            "after failures during take-off ({failed}), {} is {d:.3} m from \
                             failed {}, inside its {:.2} m exclusion circle; everyone lands",
                            ids[i].id, ids[j].id, self.radius
                        ));
                    }
                }
            }
        }
        None
    }

    /// The landing: the backup land broadcast, and every airborne check, which now only
    /// records (everyone is landing already; a hold would keep them in the air): a failure is
    /// an event and a failed agent; a lost link sends the broadcast land again while the
    /// others are still descending; a separation or geofence breach is a warning.
    fn landing<U: Uplink + ?Sized>(
        &mut self,
        now: Timestamp,
        t_s: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        let f = *self.scenario.flight();
        let since = now.saturating_since(self.phase_since);
        let land = HlCommand::land(0.0, f.landing_duration_s as f32, 0, None);
        // Backup for agents whose reliable queue is stuck: a repeated broadcast land,
        // once the unicast notify-stop has had time to arrive (a LAND before it would
        // be overridden by the streamed setpoint's priority).
        if since >= LAND_BACKUP && !self.land_broadcast {
            self.land_broadcast = true;
            uplink.broadcast(&[land.encode()], self.repeats());
        }
        let mt = self.mission_time(now);
        for i in 0..self.agents.len() {
            let battery = match self.agents[i].role {
                // A low battery warning means little to a Crazyflie already landing.
                AgentRole::Cooperative => self
                    .battery_unfit(i)
                    .filter(|r| matches!(r, FailureReason::BatteryCritical { .. })),
                _ => None,
            };
            let Some(reason) = self.unhealthy(i, now).or(battery) else {
                continue;
            };
            self.declare_failed(i, reason, t_s, mt, out);
            // Its unicast land may never have arrived; the backup broadcast covers it if it
            // is still to go out. Later, while the others still descend, send it again (a
            // land told to a Crazyflie already on the floor would lift it).
            if reason == FailureReason::LinkLost
                && self.land_broadcast
                && since < secs(f.landing_duration_s)
            {
                uplink.broadcast(&[land.encode()], self.repeats());
                self.land_until = now
                    .saturating_add(secs(f.landing_duration_s))
                    .saturating_add(Duration::from_secs(1));
            }
        }
        self.monitor(now, t_s, out);
        if now >= self.land_until {
            self.enter(out, now, t_s, FlightPhase::Done);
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
        let action = self.scenario.safety().on_failure;
        self.fail_with(i, reason, action, t_s, mt, uplink, out);
    }

    /// Declare agent `i` failed and tell it `action`.
    #[allow(clippy::too_many_arguments)]
    fn fail_with<U: Uplink + ?Sized>(
        &mut self,
        i: usize,
        reason: FailureReason,
        action: OnFailure,
        t_s: f64,
        mt: f64,
        uplink: &mut U,
        out: &mut TickOutput,
    ) {
        let Some(at) = self.declare_failed(i, reason, t_s, mt, out) else {
            return;
        };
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

    /// Declare agent `i` failed (singular where it is measured) and record why; returns where.
    fn declare_failed(
        &mut self,
        i: usize,
        reason: FailureReason,
        t_s: f64,
        mt: f64,
        out: &mut TickOutput,
    ) -> Option<Point3> {
        let z = self.scenario.flight().altitude_m;
        let a = self.agents.get_mut(i)?;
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
        Some(at)
    }

    fn singular(&self) -> Vec<SingularAgent> {
        let mut singular = Vec::new();
        for (i, a) in self.agents.iter().enumerate() {
            // A failed agent is latched where it failed; a non-cooperative one moves along its
            // path (its reference's velocity).
            let at = match a.role {
                AgentRole::Failed => a.failed_at.map(|p| (p, Point3::new(0.0, 0.0, 0.0))),
                AgentRole::Noncooperative => a.measured.or(a.desired).map(|p| (p, a.velocity)),
                AgentRole::Cooperative | AgentRole::Missing => None,
            };
            if let Some((position, velocity)) = at {
                singular.push(SingularAgent {
                    id: AgentId(i as u32),
                    position,
                    radius: self.radius,
                    velocity,
                });
            }
        }
        singular
    }

    fn plan_tick(&mut self, now: Timestamp, t_s: f64, mt: f64, z: f64, out: &mut TickOutput) {
        let singular = self.singular();
        let agents = self.scenario.agents();
        let goal_line = goal_line_heading(&self.scenario);
        for (ti, team) in self.scenario.teams().iter().enumerate() {
            self.team_agents[ti].clear();
            if team.role != Role::Cooperative {
                continue;
            }
            for &i in &team.members {
                let st = &self.agents[i];
                // As rehearsed: an agent whose grid line ended on its goal line (SOLE) leaves
                // the plan; planners that steer to goals themselves (SNCF, TVNC, TVC, ORCA)
                // keep arrived agents, which teammates wrap and other teams avoid.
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
        let started = self.profiler.as_ref().map(|(c, _)| c.now());
        let ticked = self.planner.tick(&input, &mut self.plan);
        if let (Some(t0), Some((c, prof))) = (started, self.profiler.as_mut()) {
            let d = c.now().saturating_since(t0).as_secs_f64();
            prof.ticks += 1;
            prof.busy_s += d;
            prof.max_s = prof.max_s.max(d);
        }
        if let Err(e) = ticked {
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
            // SOLE ignores goals: the grid line ends on the goal line (as rehearsed).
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
        let tick = self.summary.ticks;
        for d in &self.plan.diagnostics.teams {
            if let (true, Some(c)) = (d.replanned, &d.certificate) {
                // A field rebuilt on every tick (TVC's moving teams) is recorded when the
                // rebuilding starts and when the certificate's verdict or agent count
                // changes, not 100 times a second (docs/records.md).
                let slot = self.last_replan.get_mut(d.team.0 as usize);
                let last = slot.as_ref().and_then(|s| **s);
                if let Some(slot) = slot {
                    *slot = Some((tick, c.agents, c.passed));
                }
                let same =
                    last.is_some_and(|(t, n, ok)| t + 1 == tick && n == c.agents && ok == c.passed);
                if same {
                    continue;
                }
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
            if matches!(a.role, AgentRole::Cooperative | AgentRole::Noncooperative) {
                a.desired = a.measured.or(a.desired);
                a.velocity = Point3::new(0.0, 0.0, 0.0);
                a.acceleration = Point3::new(0.0, 0.0, 0.0);
            }
        }
    }

    /// Measured separations, tracking error and geofence; a breach holds the team (landing:
    /// a warning). The summary's closest approaches and tracking error are the mission's
    /// (`docs/records.md`); a breach during take-off or landing is in its event.
    fn monitor(&mut self, now: Timestamp, t_s: f64, out: &mut TickOutput) {
        let agents = self.scenario.agents();
        let mission = self.phase == FlightPhase::Mission;
        let mut breach: Option<String> = None;
        let singular = self.singular();
        // Healthy agents of the cooperative teams, measured: (team, agent, position).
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
        // Every pair, teammates and (TVC) agents of different teams alike: each team wraps
        // the other only while it sees it, so both are held to the same minimum.
        for (k, &(ta, i, pi)) in coop.iter().enumerate() {
            for &(tb, j, pj) in &coop[k + 1..] {
                let d = dist_xy(pi, pj);
                let (slot, which) = if ta == tb {
                    (&mut self.summary.cooperative, "")
                } else {
                    (&mut self.summary.cross_team, " (different teams)")
                };
                if mission {
                    keep_min(slot, d, t_s, &agents[i].id, &agents[j].id);
                }
                if d < self.summary.min_separation_m && breach.is_none() {
                    breach = Some(format!(
                        "{} and {}{which} are {d:.3} m apart (minimum {:.3} m)",
                        agents[i].id, agents[j].id, self.summary.min_separation_m
                    ));
                }
            }
        }
        for &(_, i, pi) in &coop {
            for sg in singular.iter().filter(|_| mission) {
                let d = dist_xy(pi, sg.position) - sg.radius;
                let other = &agents[sg.id.0 as usize].id;
                keep_min(&mut self.summary.to_singular, d, t_s, &agents[i].id, other);
            }
            // The mission's setpoints are the reference; the take-off's and the landing's
            // are checked by `unhealthy`.
            if let (Some(dp), true) = (self.agents[i].desired, mission) {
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
            // The floor is where take-off starts and landing ends.
            let floor = if self.phase == FlightPhase::Mission {
                g.min_m[2]
            } else {
                f64::NEG_INFINITY
            };
            let inside = (0..3).all(|k| {
                let v = arr(pi)[k];
                let min = if k == 2 { floor } else { g.min_m[k] };
                min <= v && v <= g.max_m[k]
            });
            if !inside && breach.is_none() {
                breach = Some(format!(
                    "{} left the geofence at ({:.2}, {:.2}, {:.2})",
                    agents[i].id, pi.x, pi.y, pi.z
                ));
            }
        }
        // Predicted: where this tick's setpoints send the healthy agents (the reference they
        // track), held to the same minimum and to the speed limit, a tick before a measured
        // breach could show.
        let limit = self.scenario.safety().speed_limit_mps;
        // Landing, the setpoints no longer fly them: the landing's descent does.
        let predicted = self.phase != FlightPhase::Landing;
        let refs: Vec<(usize, Point3, Point3)> = self
            .agents
            .iter()
            .enumerate()
            .filter(|(_, a)| predicted && a.role == AgentRole::Cooperative)
            .filter_map(|(i, a)| a.desired.map(|d| (i, d, a.velocity)))
            .collect();
        for (k, &(i, di, vi)) in refs.iter().enumerate() {
            let speed = vi.x.hypot(vi.y).hypot(vi.z);
            if speed > limit * (1.0 + 1e-9) && breach.is_none() {
                breach = Some(format!(
                    "{}'s setpoint asks for {speed:.3} m/s (limit {limit:.3} m/s)",
                    agents[i].id
                ));
            }
            for &(j, dj, _) in &refs[k + 1..] {
                let d = dist_xy(di, dj);
                if d < self.summary.min_separation_m && breach.is_none() {
                    breach = Some(format!(
                        "the setpoints of {} and {} are {d:.3} m apart (minimum {:.3} m)",
                        agents[i].id, agents[j].id, self.summary.min_separation_m
                    ));
                }
            }
        }
        if self.phase == FlightPhase::Landing {
            // Everyone is descending where they are: a hold would keep them in the air, close,
            // for longer, and stopping motors drops a Crazyflie on whoever is below.
            if let (Some(reason), false) = (breach, self.landing_warned) {
                self.landing_warned = true;
                out.events.push(FlightEvent {
                    t_s,
                    agent: None,
                    kind: EventKind::Warning {
                        message: format!("landing: {reason}; everyone goes on landing"),
                    },
                });
            }
            return;
        }
        if let (Some(reason), None) = (breach, self.hold_since) {
            self.hold_reason = Some(reason.clone());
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
        // The landing takes every agent out of the separation layer's care.
        if let Some(sep) = self.separation.as_mut() {
            sep.release(|agent| {
                out.events.push(FlightEvent {
                    t_s,
                    agent: Some(agent),
                    kind: EventKind::LayerOff,
                });
            });
        }
        self.land_until = now
            .saturating_add(secs(f.landing_duration_s))
            .saturating_add(Duration::from_secs(1));
        for i in 0..self.agents.len() {
            if self.agents[i].role == AgentRole::Missing {
                continue;
            }
            let a = &mut self.agents[i];
            a.land_from = a.measured.or(a.desired).map(|p| (p, a.sent_velocity));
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
pub(crate) mod tests {
    use super::*;
    use crate::config::{FleetSource, parse_scenario};
    use crate::uplink::RecordingUplink;
    use streamline_core::{BodyPose, PoseFrame, PoseTable, Quaternion, Vec3};
    use streamline_crtp::packet::port;
    use streamline_crtp::param::ParamValue;
    use streamline_sim::fault::{Fault, FaultAction};
    use streamline_sim::{AgentConfig, SimCrazyflie};

    /// Two Crazyflies 0.6 m apart on one dongle, for the station's unit tests.
    pub(crate) const FLEET: &str = r#"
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

    /// `text` parsed as a scenario whose fleet file is [`FLEET`].
    pub(crate) fn scenario(text: &str) -> Scenario {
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
        /// Simulated Crazyflies answering the parameter and log requests.
        cfs: Vec<SimCrazyflie>,
        /// Publish poses every this many ticks (1: 100 Hz).
        pose_every: u64,
        /// Per agent, where its body is measured instead (a misplaced or unruly Crazyflie).
        moved: Vec<Option<[f64; 3]>>,
        /// Bodies not published (lost by the mocap).
        hidden: Vec<&'static str>,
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
                cfs: (0..2)
                    .map(|_| SimCrazyflie::new(AgentConfig::default(), ms(0)))
                    .collect(),
                pose_every: 1,
                moved: vec![None, None],
                hidden: Vec::new(),
            }
        }

        /// Hand the setup packets queued since the last call to the simulated Crazyflies and
        /// their replies back as downlinks; keep only the other packets in `queued`.
        fn answer(&mut self, now: Timestamp) {
            let setup = |p: &Packet| p.port() == port::PARAM || p.port() == port::LOG;
            for (a, p) in self.up.queued.iter().filter(|(_, p)| setup(p)) {
                self.cfs[*a].handle_crtp(p, false);
            }
            self.up.queued.retain(|(_, p)| !setup(p));
            for (agent, cf) in self.cfs.iter_mut().enumerate() {
                cf.advance_to(now);
                while let Some(packet) = cf.pop_downlink() {
                    if setup(&packet) {
                        self.up
                            .pending
                            .push(UplinkEvent::Downlink { agent, packet });
                    }
                }
            }
        }

        /// Tick once; every agent measured exactly at its last setpoint (perfect tracking),
        /// at its take-off reference while it takes off, or at `start` before it has one.
        fn tick(&mut self) -> TickOutput {
            let now = ms(self.now);
            let mut at = Vec::new();
            for (i, name) in ["cf1", "cf2"].iter().enumerate() {
                let a = &self.flight.agents[i];
                let climbing = (self.flight.phase() == FlightPhase::TakingOff
                    && self.flight.hold_since.is_none()
                    && a.role == AgentRole::Cooperative)
                    .then(|| self.flight.takeoff_reference(i, now))
                    .flatten();
                let p = climbing
                    .or(a.desired)
                    .map_or([-1.0, if i == 0 { 0.3 } else { -0.3 }, 0.0], arr);
                if !self.hidden.contains(name) {
                    at.push((*name, self.moved.get(i).copied().flatten().unwrap_or(p)));
                }
            }
            if (self.now / 10) % self.pose_every == 0 {
                publish(&self.table, now, &at);
            }
            let out = self.flight.tick(now, &mut self.up, &self.table);
            self.answer(now);
            self.events.extend(out.events.iter().cloned());
            self.injected.extend(out.inject.iter().copied());
            self.now += 10;
            out
        }

        /// Tick without answering the setup (a Crazyflie that never replies).
        fn tick_silent(&mut self) -> TickOutput {
            let now = ms(self.now);
            publish(
                &self.table,
                now,
                &[("cf1", [-1.0, 0.3, 0.0]), ("cf2", [-1.0, -0.3, 0.0])],
            );
            let out = self.flight.tick(now, &mut self.up, &self.table);
            self.up
                .queued
                .retain(|(_, p)| p.port() != port::PARAM && p.port() != port::LOG);
            self.events.extend(out.events.iter().cloned());
            self.now += 10;
            out
        }

        /// Connect, then tick until the mission runs.
        fn fly_to_mission(&mut self) {
            self.connect();
            while self.flight.phase() != FlightPhase::Mission {
                self.tick();
            }
        }

        /// Whether any high-level commander packet (port 8) was broadcast.
        fn broadcast_hl(&self) -> bool {
            self.up
                .broadcasts
                .iter()
                .any(|(p, _)| p.iter().any(|p| is_cmd(p, 8)))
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
        assert_eq!(r.flight.phase(), FlightPhase::Params);
        assert!(
            !r.up
                .broadcasts
                .iter()
                .any(|(p, _)| p.iter().any(|p| is_cmd(p, 8))),
            "no take-off before the parameters are set"
        );
        while r.flight.phase() != FlightPhase::TakingOff {
            r.tick();
            assert!(r.now < 5_000, "stuck in {:?}", r.flight.phase());
        }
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
        assert_eq!(r.flight.summary().ending, Ending::Aborted);
        assert!(!r.broadcast_hl(), "no high-level broadcast");
    }

    #[test]
    fn scripted_failure_is_handed_out_and_only_a_lost_link_fails_the_agent() {
        let mut r = Rig::new(SCENARIO);
        r.fly_to_mission();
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
        assert_eq!(s.ending, Ending::Completed, "one of two failed, handled");
        r.up.pending.push(UplinkEvent::Lost {
            agent: 0,
            silent_s: 0.5,
        });
        r.tick();
        assert_eq!(r.flight.summary().ending, Ending::AllFailed);
    }

    #[test]
    fn stale_pose_fails_an_agent() {
        let mut r = Rig::new(
            SCENARIO
                .replace("kind = \"radio_silence\"", "kind = \"crash\"")
                .as_str(),
        );
        r.fly_to_mission();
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
        r.fly_to_mission();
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
        r.fly_to_mission();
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
    fn setpoints_too_close_or_too_fast_hold_the_team_before_any_measured_breach() {
        for (case, expect) in [
            ("close", "setpoints of cf1 and cf2"),
            ("fast", "m/s (limit"),
        ] {
            let mut r = Rig::new(TVC_SCENARIO);
            r.fly_to_mission();
            for _ in 0..5 {
                r.tick();
            }
            // Measured far apart; only what the setpoints ask is wrong.
            let d0 = r.flight.agents[0].desired.unwrap();
            if case == "close" {
                r.flight.agents[1].desired = Some(Point3::new(d0.x, d0.y - 0.1, d0.z));
            } else {
                r.flight.agents[1].velocity = Point3::new(1.2, 0.0, 0.0);
            }
            let mut out = TickOutput::default();
            r.flight.monitor(ms(r.now), 1.0, &mut out);
            let reason = out.events.iter().find_map(|e| match &e.kind {
                EventKind::SafetyHold { reason } => Some(reason.clone()),
                _ => None,
            });
            assert!(
                reason.as_deref().is_some_and(|m| m.contains(expect)),
                "{case}: {reason:?}"
            );
            assert!(r.flight.summary().cross_team.unwrap().distance_m > 0.5);
        }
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
        assert_eq!(s.ending, Ending::Completed);
        assert!(!s.replans.is_empty() && s.replans[0].certificate.passed);
    }

    /// Connect and tick until the take-off was sent.
    fn take_off(r: &mut Rig) {
        r.connect();
        while r.flight.phase() < FlightPhase::TakingOff {
            r.tick();
            assert!(r.now < 10_000, "stuck in {:?}", r.flight.phase());
        }
    }

    fn aborted(r: &Rig) -> Option<String> {
        r.events.iter().find_map(|e| match &e.kind {
            EventKind::Aborted { reason } => Some(reason.clone()),
            _ => None,
        })
    }

    /// Tick until the flight is done (bounded).
    fn finish(r: &mut Rig) {
        while !r.tick().done {
            assert!(r.now < 120_000, "stuck in {:?}", r.flight.phase());
        }
    }

    #[test]
    fn swapped_bodies_abort_before_take_off_naming_the_pair_and_nothing_flies() {
        let mut r = Rig::new(SCENARIO);
        // cf1's body stands at cf2's start and cf2's at cf1's.
        r.moved = vec![Some([-1.0, -0.3, 0.0]), Some([-1.0, 0.3, 0.0])];
        r.connect();
        finish(&mut r);
        let reason = aborted(&r).expect("aborted");
        assert!(
            reason.starts_with("not standing where the scenario starts them: cf1 (rigid body cf1) is at (-1.00, -0.30, 0.00), 0.60 m from its start (-1.00, 0.30), at cf2's start"),
            "{reason}"
        );
        assert!(
            reason.ends_with(
                "cf1 and cf2 look swapped: check their rigid_body names in the fleet file"
            ),
            "{reason}"
        );
        assert!(r.flight.summary().aborted);
        assert!(!took_off(&r), "no take-off broadcast");
        assert!(!r.broadcast_hl(), "no high-level command at all");
        assert!(
            !r.up.queued.iter().any(|(_, p)| p.port() == 8),
            "no unicast high-level command"
        );
        assert_eq!(r.up.setpoint_count, 0, "no setpoint");
        assert!(!phases(&r.events).contains(&FlightPhase::TakingOff));
    }

    #[test]
    fn one_body_for_two_agents_aborts_before_take_off() {
        let mut r = Rig::new(SCENARIO);
        // Both tracked at cf1's start (the same rigid body twice, or cf2 stacked on cf1).
        r.moved = vec![None, Some([-1.0, 0.3, 0.05])];
        r.connect();
        finish(&mut r);
        let reason = aborted(&r).expect("aborted");
        assert!(
            reason.contains("cf1 and cf2 are tracked 0.000 m apart (less than 2 mu = 0.100 m)"),
            "{reason}"
        );
        assert!(!took_off(&r));
    }

    #[test]
    fn a_body_within_the_start_tolerance_takes_off() {
        let text = SCENARIO.replace(
            "landing_duration_s = 2.0 }",
            "landing_duration_s = 2.0, start_tolerance_m = 0.3 }",
        );
        for (tolerance, flies) in [(SCENARIO.to_string(), false), (text, true)] {
            let mut r = Rig::new(&tolerance);
            // 0.2 m from its start: outside the default 0.15 m, inside 0.3 m.
            r.moved = vec![Some([-0.8, 0.3, 0.0]), None];
            r.connect();
            while r.flight.phase() < FlightPhase::TakingOff && !r.tick().done {
                assert!(r.now < 10_000);
            }
            assert_eq!(took_off(&r), flies, "{:?}", aborted(&r));
        }
    }

    #[test]
    fn a_lost_link_during_take_off_lands_that_agent_the_other_climbs_on_and_flies_the_mission() {
        let text = SCENARIO.replace(
            "link_loss_s = 0.5",
            "link_loss_s = 0.5, on_failure = \"land\"",
        );
        let mut r = Rig::new(&text);
        take_off(&mut r);
        let queued = r.up.queued.len();
        for _ in 0..50 {
            r.tick();
        }
        r.up.pending.push(UplinkEvent::Lost {
            agent: 1,
            silent_s: 0.5,
        });
        r.tick();
        assert_eq!(r.flight.phase(), FlightPhase::TakingOff);
        assert_eq!(r.flight.agents[1].role, AgentRole::Failed);
        assert_eq!(r.flight.agents[0].role, AgentRole::Cooperative);
        let e = r
            .events
            .iter()
            .find(|e| matches!(e.kind, EventKind::FailureDetected { .. }))
            .unwrap();
        match e.kind {
            EventKind::FailureDetected {
                reason: FailureReason::LinkLost,
                position,
                mission_t_s,
            } => {
                assert!(
                    position[2] > 0.0 && position[2] < 1.0,
                    "mid-climb: {position:?}"
                );
                assert!(mission_t_s < -1.0, "before the mission: {mission_t_s}");
            }
            ref other => panic!("{other:?}"),
        }
        // cf2 told notify-stop then land; cf1 told nothing: it climbs on, no setpoint.
        let told: Vec<&(usize, Packet)> = r.up.queued[queued..]
            .iter()
            .filter(|(_, p)| p.port() != port::PARAM && p.port() != port::LOG)
            .collect();
        assert_eq!(told.len(), 2, "{told:?}");
        assert!(told.iter().all(|(a, _)| *a == 1));
        assert!(NotifySetpointsStop::decode(&told[0].1).is_ok());
        assert!(matches!(
            HlCommand::decode(&told[1].1).unwrap(),
            HlCommand::Land2 { .. }
        ));
        assert_eq!(r.up.setpoint_count, 0, "the others hold their take-off");
        // The mission starts with cf1 only: only it streams setpoints.
        while r.flight.phase() == FlightPhase::TakingOff {
            r.tick();
        }
        assert_eq!(r.flight.phase(), FlightPhase::Mission);
        assert!(aborted(&r).is_none());
        r.tick();
        assert!(r.up.setpoints.contains_key(&0) && !r.up.setpoints.contains_key(&1));
        assert_eq!(
            r.flight.summary().failures,
            vec![(
                "cf2".to_string(),
                r.flight.summary().failures[0].1,
                "link_lost"
            )]
        );
    }

    #[test]
    fn after_a_take_off_failure_the_mission_starts_only_if_the_rest_may_fly() {
        // cf1 stands 0.6 m from cf2, inside the 0.7 m exclusion circle cf2 gets when it fails.
        let text = SCENARIO.replace("exclusion_radius_m = 0.4", "exclusion_radius_m = 0.7");
        let mut r = Rig::new(&text);
        take_off(&mut r);
        for _ in 0..50 {
            r.tick();
        }
        r.up.pending.push(UplinkEvent::Lost {
            agent: 1,
            silent_s: 0.5,
        });
        r.tick();
        assert_eq!(r.flight.agents[1].role, AgentRole::Failed);
        assert_eq!(
            r.flight.phase(),
            FlightPhase::TakingOff,
            "cf1 climbs on to its take-off point"
        );
        assert!(aborted(&r).is_none());
        while r.flight.phase() == FlightPhase::TakingOff {
            r.tick();
        }
        assert_eq!(r.flight.phase(), FlightPhase::Landing);
        let reason = aborted(&r).expect("aborted");
        assert!(
            reason.starts_with(
                "after failures during take-off (cf2 (link_lost)), cf1 is 0.600 m from failed cf2, inside its 0.70 m exclusion circle"
            ),
            "{reason}"
        );
        finish(&mut r);
        assert!(!phases(&r.events).contains(&FlightPhase::Mission));
        assert!(r.flight.summary().aborted);
    }

    #[test]
    fn a_late_tick_counts_no_pose_as_stale_the_next_one_decides() {
        for caught_up in [true, false] {
            let mut r = Rig::new(SCENARIO);
            take_off(&mut r);
            for _ in 0..30 {
                r.tick();
            }
            // The process stalls 150 ms: no tick, no pose (its mocap thread starved too).
            r.now += 150;
            let now = ms(r.now);
            r.flight.tick(now, &mut r.up, &r.table);
            r.now += 10;
            assert!(r.flight.summary().failures.is_empty(), "late tick");
            if caught_up {
                r.tick();
                assert!(r.flight.summary().failures.is_empty());
            } else {
                let now = ms(r.now);
                r.flight.tick(now, &mut r.up, &r.table);
                let f = r.flight.summary().failures;
                assert_eq!(f.len(), 2, "{f:?}");
                assert!(f.iter().all(|f| f.2 == "pose_stale"));
            }
        }
    }

    #[test]
    fn every_agent_failed_during_take_off_lands_everyone_and_aborts() {
        let mut r = Rig::new(SCENARIO);
        take_off(&mut r);
        for _ in 0..30 {
            r.tick();
        }
        for agent in 0..2 {
            r.up.pending.push(UplinkEvent::Lost {
                agent,
                silent_s: 0.5,
            });
        }
        r.tick();
        assert_eq!(r.flight.phase(), FlightPhase::Landing);
        let reason = aborted(&r).expect("aborted");
        assert!(
            reason.starts_with(
                "no cooperative agent left healthy after failures during take-off: cf1 (link_lost), cf2 (link_lost)"
            ),
            "{reason}"
        );
        finish(&mut r);
        assert!(r.flight.summary().aborted);
        assert!(!phases(&r.events).contains(&FlightPhase::Mission));
        // Both told to land (hover was their on_failure; landing everyone overrides it).
        for agent in 0..2 {
            let last =
                r.up.queued
                    .iter()
                    .rev()
                    .find(|(a, p)| *a == agent && p.port() == 8);
            assert!(matches!(
                last.map(|(_, p)| HlCommand::decode(p).unwrap()),
                Some(HlCommand::Land2 { .. })
            ));
        }
    }

    #[test]
    fn a_separation_breach_during_take_off_holds_then_lands_everyone() {
        let text = SCENARIO.replace(
            "link_loss_s = 0.5",
            "link_loss_s = 0.5, tracking_error_limit_m = 0.5",
        );
        let mut r = Rig::new(&text);
        take_off(&mut r);
        for _ in 0..80 {
            r.tick();
        }
        // Both drift towards each other while climbing: 0.1 m apart, below the 0.15 m minimum.
        let z = r.flight.takeoff_reference(0, ms(r.now)).unwrap().z;
        r.moved = vec![Some([-1.0, 0.05, z]), Some([-1.0, -0.05, z])];
        let held_at = r.now;
        r.tick();
        assert!(
            r.flight
                .agents
                .iter()
                .all(|a| a.role == AgentRole::Cooperative)
        );
        assert!(r.events.iter().any(|e| matches!(
            &e.kind,
            EventKind::SafetyHold { reason } if reason.contains("cf1 and cf2 are 0.100 m apart")
        )));
        assert_eq!(r.flight.summary().safety_holds, 1);
        // Held where they are: streamed setpoints take over from the take-off.
        r.tick();
        assert!(r.up.setpoints.contains_key(&0) && r.up.setpoints.contains_key(&1));
        assert!((r.flight.agents[0].desired.unwrap().y - 0.05).abs() < 1e-9);
        while r.flight.phase() == FlightPhase::TakingOff {
            r.tick();
        }
        assert_eq!(r.flight.phase(), FlightPhase::Landing);
        assert!(r.now - held_at >= 2_000, "after the hold");
        let reason = aborted(&r).expect("aborted");
        assert!(
            reason.starts_with("safety hold during take-off: cf1 and cf2 are 0.100 m apart"),
            "{reason}"
        );
        finish(&mut r);
        assert!(!phases(&r.events).contains(&FlightPhase::Mission));
        assert!(
            r.flight.summary().cooperative.is_none(),
            "the summary's closest approaches are the mission's"
        );
    }

    #[test]
    fn battery_critical_during_take_off_lands_that_agent() {
        let mut r = Rig::new(SCENARIO);
        take_off(&mut r);
        r.cfs[1].apply_fault(FaultAction::Inject(Fault::BatterySag { volts: 0.6 }));
        while r.flight.phase() == FlightPhase::TakingOff {
            r.tick();
        }
        let s = r.flight.summary();
        assert_eq!(s.failures.len(), 1, "{:?}", s.failures);
        assert_eq!(
            (s.failures[0].0.as_str(), s.failures[0].2),
            ("cf2", "battery_critical")
        );
        assert!(
            s.failures[0].1 < s.mission_start_s.unwrap(),
            "during the take-off"
        );
        assert!(r.events.iter().any(|e| e.agent == Some(1)
            && e.kind
                == EventKind::Told {
                    action: OnFailure::Land
                }));
        assert_eq!(r.flight.phase(), FlightPhase::Mission, "cf1 flies on");
        assert!(aborted(&r).is_none());
    }

    #[test]
    fn tracking_during_take_off_is_against_the_climb() {
        let mut r = Rig::new(SCENARIO);
        take_off(&mut r);
        let t0 = r.now;
        // cf1 never leaves the floor.
        r.moved = vec![Some([-1.0, 0.3, 0.0]), None];
        // Still on the floor 0.5 s in: the climb has hardly begun (and a start is late).
        while r.now < t0 + 500 {
            r.tick();
        }
        assert!(
            r.flight.summary().failures.is_empty(),
            "not against the altitude"
        );
        while r.now < t0 + 1500 {
            r.tick();
        }
        let s = r.flight.summary();
        assert_eq!(s.failures.len(), 1, "{:?}", s.failures);
        assert_eq!(
            (s.failures[0].0.as_str(), s.failures[0].2),
            ("cf1", "tracking_error")
        );
        let t_takeoff = r
            .events
            .iter()
            .find_map(|e| (e.kind == EventKind::Phase(FlightPhase::TakingOff)).then_some(e.t_s))
            .unwrap();
        // rest_to_rest((t - 0.3) / 2) passes 0.15 m near t = 0.96 s.
        let since = s.failures[0].1 - t_takeoff;
        assert!(
            (0.9..1.1).contains(&since),
            "failed {since} s into the take-off"
        );
    }

    /// Fly to the mission, run it 0.5 s, then land (Ctrl-C), ticking past the backup land.
    fn to_landing(r: &mut Rig) {
        r.fly_to_mission();
        for _ in 0..50 {
            r.tick();
        }
        r.flight.interrupt();
        for _ in 0..40 {
            r.tick();
        }
        assert_eq!(r.flight.phase(), FlightPhase::Landing);
    }

    #[test]
    fn a_stale_pose_during_landing_is_a_failure_and_the_landing_goes_on() {
        let mut r = Rig::new(SCENARIO);
        to_landing(&mut r);
        let (queued, broadcasts, until) = (
            r.up.queued.len(),
            r.up.broadcasts.len(),
            r.flight.land_until,
        );
        r.hidden = vec!["cf1"];
        for _ in 0..30 {
            r.tick();
        }
        assert_eq!(r.flight.agents[0].role, AgentRole::Failed);
        assert!(r.events.iter().any(|e| e.agent == Some(0)
            && matches!(
                e.kind,
                EventKind::FailureDetected {
                    reason: FailureReason::PoseStale { .. },
                    ..
                }
            )));
        assert_eq!(r.flight.summary().failures[0].2, "pose_stale");
        // Nothing new told: it is landing already.
        assert_eq!(r.up.queued.len(), queued);
        assert!(
            !r.up.broadcasts[broadcasts..]
                .iter()
                .any(|(p, _)| p.iter().any(|p| p.port() == 8))
        );
        assert_eq!(r.flight.land_until, until);
        assert_eq!(r.flight.agents[1].role, AgentRole::Cooperative);
        finish(&mut r);
        assert!(!r.flight.summary().aborted);
    }

    #[test]
    fn tracking_during_landing_is_against_the_course_of_the_stop() {
        let mut r = Rig::new(SCENARIO);
        to_landing(&mut r);
        let (p0, v) = r.flight.agents[0].land_from.unwrap();
        assert!(v.x > 0.1, "landing while it flies east: {v:?}");
        // Carried on east by the stop (within speed x (0.3 s + 0.227 x 2 s)): on course.
        let on = [p0.x + 0.1, p0.y, 0.5];
        r.moved = vec![Some(on), None];
        for _ in 0..20 {
            r.tick();
        }
        assert!(
            r.flight.summary().failures.is_empty(),
            "{:?}",
            r.flight.summary().failures
        );
        let queued = r.up.queued.len();
        // 0.2 m sideways: off course.
        r.moved = vec![Some([p0.x, p0.y + 0.2, 0.5]), None];
        r.tick();
        let f = r.flight.summary().failures;
        assert_eq!(f.len(), 1, "{f:?}");
        assert_eq!((f[0].0.as_str(), f[0].2), ("cf1", "tracking_error"));
        assert_eq!(r.up.queued.len(), queued, "recorded; nothing more told");
        finish(&mut r);
        assert!(!r.flight.summary().aborted);
    }

    #[test]
    fn a_lost_link_during_landing_sends_the_broadcast_land_again() {
        let mut r = Rig::new(SCENARIO);
        to_landing(&mut r);
        let lands = |r: &Rig| {
            r.up.broadcasts
                .iter()
                .filter(|(p, _)| {
                    p.iter()
                        .any(|p| matches!(HlCommand::decode(p), Ok(HlCommand::Land2 { .. })))
                })
                .count()
        };
        assert_eq!(lands(&r), 1, "the backup broadcast");
        let until = r.flight.land_until;
        r.up.pending.push(UplinkEvent::Lost {
            agent: 1,
            silent_s: 0.5,
        });
        r.tick();
        assert_eq!(r.flight.agents[1].role, AgentRole::Failed);
        assert_eq!(lands(&r), 2);
        assert_eq!(
            r.up.broadcasts.last().unwrap().1,
            15,
            "with the command repeats"
        );
        assert!(
            r.flight.land_until > until,
            "the landing lasts until it has landed"
        );
        finish(&mut r);
    }

    #[test]
    fn a_separation_breach_during_landing_is_recorded_and_everyone_lands() {
        let text = SCENARIO.replace(
            "link_loss_s = 0.5",
            "link_loss_s = 0.5, tracking_error_limit_m = 0.5",
        );
        let mut r = Rig::new(&text);
        to_landing(&mut r);
        let holds = r.flight.summary().safety_holds;
        let (x0, x1) = (
            r.flight.agents[0].desired.unwrap().x,
            r.flight.agents[1].desired.unwrap().x,
        );
        r.moved = vec![Some([x0, 0.05, 0.5]), Some([x1, -0.05, 0.5])];
        for _ in 0..20 {
            r.tick();
        }
        let warnings: Vec<&String> = r
            .events
            .iter()
            .filter_map(|e| match &e.kind {
                EventKind::Warning { message } if message.starts_with("landing: ") => Some(message),
                _ => None,
            })
            .collect();
        assert_eq!(warnings.len(), 1, "once: {warnings:?}");
        assert!(warnings[0].contains("cf1 and cf2 are"), "{}", warnings[0]);
        assert!(warnings[0].ends_with("everyone goes on landing"));
        let s = r.flight.summary();
        assert_eq!(s.safety_holds, holds, "no hold");
        assert!(
            s.cooperative.unwrap().distance_m > 0.5,
            "the summary's closest approaches are the mission's"
        );
        assert!(
            r.flight
                .agents
                .iter()
                .all(|a| a.role == AgentRole::Cooperative)
        );
        finish(&mut r);
    }

    #[test]
    fn first_interrupt_lands_in_place_second_stops_the_motors() {
        let mut r = Rig::new(SCENARIO);
        r.fly_to_mission();
        for _ in 0..50 {
            r.tick();
        }
        r.flight.interrupt();
        r.tick();
        assert_eq!(r.flight.phase(), FlightPhase::Landing);
        assert!(r.events.iter().any(|e| e.kind == EventKind::Interrupted));
        assert_eq!(r.flight.summary().ending, Ending::Interrupted);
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
        assert_eq!(r.flight.summary().ending, Ending::EmergencyStop);
        let (p, repeats) = r.up.broadcasts.last().unwrap();
        assert_eq!(
            LocalizationGeneric::decode(&p[0]).unwrap(),
            LocalizationGeneric::EmergencyStop
        );
        assert_eq!(
            SupervisorCommand::decode(&p[1]).unwrap(),
            SupervisorCommand::EmergencyStop,
            "the supervisor's stop for protocol 12 and later"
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
        assert!(!r.broadcast_hl(), "no high-level broadcast");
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

    fn phases(events: &[FlightEvent]) -> Vec<FlightPhase> {
        events
            .iter()
            .filter_map(|e| match e.kind {
                EventKind::Phase(p) => Some(p),
                _ => None,
            })
            .collect()
    }

    /// Whether a take-off was broadcast.
    fn took_off(r: &Rig) -> bool {
        r.up.broadcasts.iter().any(|(p, _)| {
            p.iter().any(|p| {
                is_cmd(p, 8) && matches!(HlCommand::decode(p), Ok(HlCommand::Takeoff2 { .. }))
            })
        })
    }

    #[test]
    fn params_phase_sets_the_flight_parameters_and_the_scenarios_on_every_crazyflie() {
        let text = SCENARIO.to_string() + "\n[params]\n\"posCtlPid.xyVelMax\" = 0.5\n";
        let mut r = Rig::new(&text);
        // Firmware defaults before: high-level commander flag off, velocity limit 1 m/s.
        assert_eq!(
            r.cfs[0].params().get_by_name("commander.enHighLevel"),
            Some(ParamValue::U8(0))
        );
        r.connect();
        while r.flight.phase() < FlightPhase::TakingOff {
            r.tick();
            assert!(r.now < 5_000, "stuck in {:?}", r.flight.phase());
        }
        assert_eq!(
            &phases(&r.events)[..4],
            &[
                FlightPhase::Connecting,
                FlightPhase::Params,
                FlightPhase::MocapWait,
                FlightPhase::TakingOff
            ]
        );
        for cf in &r.cfs {
            let p = cf.params();
            assert_eq!(
                p.get_by_name("commander.enHighLevel"),
                Some(ParamValue::U8(1))
            );
            assert_eq!(
                p.get_by_name("stabilizer.estimator"),
                Some(ParamValue::U8(2))
            );
            assert_eq!(
                p.get_by_name("posCtlPid.xyVelMax"),
                Some(ParamValue::F32(0.5))
            );
            // Full-state setpoints (the default): Mellinger, which uses their feed-forward.
            assert_eq!(
                p.get_by_name("stabilizer.controller"),
                Some(ParamValue::U8(2))
            );
            assert_eq!(cf.logs().running_blocks(), 1, "the battery block");
        }
        for agent in 0..2 {
            let set: Vec<&str> = r
                .events
                .iter()
                .filter(|e| e.agent == Some(agent))
                .filter_map(|e| match &e.kind {
                    EventKind::ParamSet { name, .. } => Some(name.as_str()),
                    _ => None,
                })
                .collect();
            assert_eq!(set.len(), 4, "{set:?}");
            assert!(r.events.iter().any(|e| e.agent == Some(agent)
                && matches!(e.kind, EventKind::BatteryLog { period_ms: 200 })));
            assert!(r.events.iter().any(|e| e.agent == Some(agent)
                && matches!(e.kind, EventKind::MocapReady { rate_hz } if (rate_hz - 100.0).abs() < 1.0)));
        }
        // One parameter and one log TOC per Crazyflie.
        let tocs = r
            .events
            .iter()
            .filter(|e| matches!(e.kind, EventKind::Toc { .. }))
            .count();
        assert_eq!(tocs, 4);
    }

    #[test]
    fn a_scenario_parameter_missing_from_the_toc_aborts_naming_it() {
        let text = SCENARIO.to_string() + "\n[params]\n\"ring.effect\" = 7\n";
        let mut r = Rig::new(&text);
        r.connect();
        while !r.tick().done {
            assert!(r.now < 15_000, "never gave up");
        }
        assert!(r.flight.summary().aborted);
        assert!(!took_off(&r));
        assert!(r.events.iter().any(|e| matches!(
            &e.kind,
            EventKind::ParamFailed { name, reason } if name == "ring.effect" && reason.contains("TOC")
        )));
        assert!(r.events.iter().any(|e| matches!(
            &e.kind,
            EventKind::Aborted { reason } if reason.contains("ring.effect") && reason.contains("cf1")
        )));
    }

    #[test]
    fn silent_parameter_requests_time_out_without_taking_off() {
        let mut r = Rig::new(SCENARIO);
        r.connect();
        // The Crazyflies never answer: drop every setup packet.
        while !r.tick_silent().done {
            assert!(r.now < 30_000, "never gave up");
        }
        assert!(r.flight.summary().aborted);
        assert!(!took_off(&r));
        assert_eq!(
            phases(&r.events),
            [
                FlightPhase::Connecting,
                FlightPhase::Params,
                FlightPhase::Done
            ]
        );
        let reason = r
            .events
            .iter()
            .find_map(|e| match &e.kind {
                EventKind::Aborted { reason } => Some(reason.clone()),
                _ => None,
            })
            .unwrap();
        assert!(reason.contains("cf1") && reason.contains("cf2"), "{reason}");
    }

    #[test]
    fn mocap_below_the_healthy_rate_aborts_before_take_off_and_says_why() {
        let mut r = Rig::new(SCENARIO);
        r.pose_every = 2; // 50 Hz, below the default 80 Hz
        r.connect();
        while !r.tick().done {
            assert!(r.now < 30_000, "never gave up");
        }
        assert!(r.flight.summary().aborted);
        assert!(!took_off(&r));
        assert_eq!(
            phases(&r.events),
            [
                FlightPhase::Connecting,
                FlightPhase::Params,
                FlightPhase::MocapWait,
                FlightPhase::Done
            ]
        );
        assert!(r.events.iter().any(|e| matches!(
            &e.kind,
            EventKind::Aborted { reason } if reason.contains("cf1: 50 Hz outside 80-120 Hz")
        )));
    }

    #[test]
    fn battery_critical_lands_the_agent_which_becomes_singular() {
        let mut r = Rig::new(
            SCENARIO
                .replace("kind = \"radio_silence\"", "kind = \"battery_critical\"")
                .as_str(),
        );
        r.fly_to_mission();
        for _ in 0..50 {
            r.tick();
        }
        assert!(r.flight.summary().failures.is_empty());
        // The battery of cf2 sags 0.6 V: from about 4.2 V to 3.6 V, below 3.7 V critical.
        r.cfs[1].apply_fault(FaultAction::Inject(Fault::BatterySag { volts: 0.6 }));
        let queued_before = r.up.queued.len();
        for _ in 0..200 {
            r.tick();
        }
        let s = r.flight.summary();
        assert_eq!(s.failures.len(), 1, "{:?}", s.failures);
        assert_eq!(
            (s.failures[0].0.as_str(), s.failures[0].2),
            ("cf2", "battery_critical")
        );
        assert_eq!(r.flight.agents[1].role, AgentRole::Failed);
        assert!(r.events.iter().any(|e| e.agent == Some(1)
            && matches!(e.kind, EventKind::Battery { level: BatteryLevel::Critical, threshold_v, .. } if threshold_v == 3.7)));
        // Told to land whatever on_failure says (hover here).
        assert!(r.events.iter().any(|e| e.agent == Some(1)
            && e.kind
                == EventKind::Told {
                    action: OnFailure::Land
                }));
        let told: Vec<HlCommand> = r.up.queued[queued_before..]
            .iter()
            .filter(|(a, p)| *a == 1 && p.port() == 8)
            .map(|(_, p)| HlCommand::decode(p).unwrap())
            .collect();
        assert!(
            matches!(told.as_slice(), [HlCommand::Land2 { .. }]),
            "{told:?}"
        );
        // The team replans around it.
        assert!(r.events.iter().any(|e| matches!(
            &e.kind,
            EventKind::Replan { certificate, .. } if certificate.agents == 1
        )));
    }

    #[test]
    fn battery_warning_is_an_event_and_lands_only_when_the_scenario_says_so() {
        for (on_warning, fails) in [("warn", false), ("land", true)] {
            let text = SCENARIO
                .replace(
                    "link_loss_s = 0.5",
                    &format!("link_loss_s = 0.5, on_battery_warning = \"{on_warning}\""),
                )
                .replace("kind = \"radio_silence\"", "kind = \"battery_critical\"");
            let mut r = Rig::new(&text);
            r.fly_to_mission();
            // 4.19 V at rest minus 0.45 V: 3.74 V, between 3.7 and 3.8.
            r.cfs[0].apply_fault(FaultAction::Inject(Fault::BatterySag { volts: 0.45 }));
            for _ in 0..200 {
                r.tick();
            }
            assert!(
                r.events.iter().any(|e| e.agent == Some(0)
                    && matches!(
                        e.kind,
                        EventKind::Battery {
                            level: BatteryLevel::Warning,
                            ..
                        }
                    )),
                "{on_warning}"
            );
            let failures = r.flight.summary().failures;
            assert_eq!(!failures.is_empty(), fails, "{on_warning}: {failures:?}");
            if fails {
                assert_eq!(failures[0].2, "battery_warning");
            }
        }
    }

    #[test]
    fn a_critical_battery_before_take_off_aborts() {
        let mut r = Rig::new(SCENARIO);
        r.cfs[0].apply_fault(FaultAction::Inject(Fault::BatterySag { volts: 0.8 }));
        r.connect();
        // Hold the mocap back so that the battery samples outlast the hold time on the ground.
        r.pose_every = 1000;
        while !r.tick().done {
            assert!(r.now < 30_000);
        }
        assert!(!took_off(&r));
        assert!(r.events.iter().any(|e| matches!(
            &e.kind,
            EventKind::Aborted { reason } if reason.contains("battery too low to take off: cf1 (battery_critical")
        )));
    }

    #[test]
    fn latency_and_mocap_rate_above_the_band_warn_once() {
        let mut r = Rig::new(SCENARIO);
        let warnings = |r: &Rig, what: &str| {
            r.events
                .iter()
                .filter(
                    |e| matches!(&e.kind, EventKind::Warning { message } if message.contains(what)),
                )
                .count()
        };
        for mean_s in [0.004, 0.015, 0.02, 0.003, 0.012] {
            r.up.pending.push(UplinkEvent::Latency { agent: 1, mean_s });
            r.tick();
        }
        assert_eq!(warnings(&r, "cf2: unicast latency"), 2);
        assert!(r.events.iter().any(|e| matches!(&e.kind,
            EventKind::Warning { message } if message == "cf2: unicast latency 15.0 ms above 10.0 ms")));
        // 200 Hz mocap in flight: above Crazyswarm2's 120 Hz.
        let mut r2 = Rig::new(SCENARIO);
        r2.connect();
        while r2.flight.phase() != FlightPhase::Mission {
            r2.tick();
        }
        assert_eq!(warnings(&r2, "above 120 Hz"), 0);
        for _ in 0..100 {
            let now = ms(r2.now);
            r2.tick();
            // A second pose of each body 5 ms after the tick's.
            let p = r2.flight.agents[0].desired.map_or([0.0; 3], arr);
            let q = r2.flight.agents[1].desired.map_or([0.0; 3], arr);
            let later = now.saturating_add(Duration::from_millis(5));
            publish(&r2.table, later, &[("cf1", p), ("cf2", q)]);
        }
        assert_eq!(warnings(&r2, "cf1: mocap rate"), 1);
        assert_eq!(warnings(&r2, "above 120 Hz"), 2, "one per body");
    }

    #[test]
    fn a_missing_crazyflie_is_left_on_the_ground_when_the_scenario_allows_it() {
        let text = SCENARIO
            .replace(
                "landing_duration_s = 2.0 }",
                "landing_duration_s = 2.0, missing_allowed = 1 }",
            )
            .replace(
                "[[timeline.events]]\nt_s = 1.0\nagent = \"cf2\"\nkind = \"radio_silence\"\n",
                "",
            );
        let mut r = Rig::new(&text);
        // cf2's body is tracked on cf1's start: the start check leaves a missing agent out.
        r.moved = vec![None, Some([-1.0, 0.3, 0.0])];
        // Only cf1 ever answers.
        r.up.pending.push(UplinkEvent::Connected { agent: 0 });
        while !r.tick().done {
            assert!(r.now < 60_000, "never finished");
        }
        let s = r.flight.summary();
        assert!(!s.aborted);
        assert_eq!(s.missing, vec!["cf2".to_string()]);
        assert!(r.events.iter().any(|e| e.agent == Some(1)
            && matches!(e.kind, EventKind::Missing { after_s } if after_s == 10.0)));
        // Take-off went to cf1 alone, by unicast: a broadcast would reach cf2 too.
        assert!(!took_off(&r));
        let to_cf1: Vec<HlCommand> =
            r.up.queued
                .iter()
                .filter(|(a, p)| *a == 0 && p.port() == 8)
                .map(|(_, p)| HlCommand::decode(p).unwrap())
                .collect();
        assert!(
            matches!(to_cf1.first(), Some(HlCommand::Takeoff2 { .. })),
            "{to_cf1:?}"
        );
        assert!(!r.up.queued.iter().any(|(a, _)| *a == 1), "nothing for cf2");
        assert!(!r.up.setpoints.contains_key(&1));
        // cf1 flew its mission to its goal.
        assert_eq!(s.goals[0].0, "cf1");
        assert!(s.goals[0].1.is_some(), "{:?}", s.goals);
        assert_eq!(r.flight.agents[1].role, AgentRole::Missing);
        // Without the allowance the same start aborts.
        let mut r = Rig::new(SCENARIO);
        r.up.pending.push(UplinkEvent::Connected { agent: 0 });
        while !r.tick().done {}
        assert!(r.events.iter().any(|e| matches!(&e.kind,
            EventKind::Aborted { reason } if reason == "not connected after 10.0 s: cf2 (0 may be missing)")));
    }

    #[test]
    fn a_later_crazyflie_finds_both_tocs_in_the_crc_cache() {
        let mut r = Rig::new(SCENARIO);
        r.up.pending.push(UplinkEvent::Connected { agent: 0 });
        let from_cache = |r: &Rig, agent| -> Vec<bool> {
            r.events
                .iter()
                .filter(|e| e.agent == Some(agent))
                .filter_map(|e| match e.kind {
                    EventKind::Toc { from_cache, .. } => Some(from_cache),
                    _ => None,
                })
                .collect()
        };
        while from_cache(&r, 0).len() < 2 {
            r.tick();
            assert!(r.now < 5_000);
        }
        assert_eq!(from_cache(&r, 0), [false, false], "downloaded");
        r.up.pending.push(UplinkEvent::Connected { agent: 1 });
        while r.flight.phase() < FlightPhase::TakingOff {
            r.tick();
            assert!(r.now < 10_000);
        }
        assert_eq!(from_cache(&r, 1), [true, true], "same firmware, same CRCs");
    }
}
