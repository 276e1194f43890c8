//! Phase two: validated configuration. A [`Scenario`] is built only by
//! [`parse_scenario`](super::parse_scenario) and hands out shared references, so a value of it
//! always satisfies every check in `docs/scenarios.md`.

use std::collections::BTreeMap;
use std::time::Duration;

use streamline_core::{FrameTransform, Timestamp};

pub use super::budget::DongleBudget;
pub use super::geometry::{Box3, Obstacle, Vec2};

/// A Crazyflie type: battery thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct CfType {
    /// Free text from the fleet file.
    pub description: Option<String>,
    /// Warning voltage, volts (above `battery_critical_v`).
    pub battery_warning_v: f64,
    /// Critical voltage, volts.
    pub battery_critical_v: f64,
}

/// How the station reaches a Crazyflie. Validation parses the URI with the radio grammar
/// (`streamline_crtp::uri`, which `streamline-radio` re-exports), so it always parses again;
/// the dongle part is kept as written, for the radio budget and `[[radio.dongles]]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Link {
    /// `radio://DONGLE/...`.
    Radio {
        /// The URI as written.
        uri: String,
        /// The dongle part (an index such as `0`, or a serial).
        dongle: String,
    },
    /// `udp://HOST[:PORT]`.
    Udp {
        /// The URI as written.
        uri: String,
    },
}

impl Link {
    /// The URI as written.
    pub fn uri(&self) -> &str {
        match self {
            Link::Radio { uri, .. } | Link::Udp { uri } => uri,
        }
    }
}

/// One Crazyflie of the fleet.
#[derive(Debug, Clone, PartialEq)]
pub struct Crazyflie {
    /// Unique name (`cf4`).
    pub id: String,
    /// How to reach it.
    pub link: Link,
    /// Unique rigid-body name in the motion-capture system.
    pub rigid_body: String,
    /// Where it sits before take-off, `[x, y, z]` metres, world frame.
    pub initial_position_m: [f64; 3],
    /// Key into [`Fleet::types`].
    pub cf_type: String,
    /// Whether scenarios may use it.
    pub enabled: bool,
}

/// The lab's Crazyflies and their types.
#[derive(Debug, Clone, PartialEq)]
pub struct Fleet {
    pub(crate) file: String,
    pub(crate) types: BTreeMap<String, CfType>,
    pub(crate) crazyflies: Vec<Crazyflie>,
}

impl Fleet {
    /// The file it came from (the scenario's own name when inline).
    pub fn file(&self) -> &str {
        &self.file
    }

    /// Types by name.
    pub fn types(&self) -> &BTreeMap<String, CfType> {
        &self.types
    }

    /// Crazyflies in file order; ids and rigid-body names are unique, and no two enabled ones
    /// share a link (URI, or channel, rate and address).
    pub fn crazyflies(&self) -> &[Crazyflie] {
        &self.crazyflies
    }

    /// The Crazyflie with this id.
    pub fn get(&self, id: &str) -> Option<&Crazyflie> {
        self.crazyflies.iter().find(|c| c.id == id)
    }

    /// The type of a Crazyflie (always present after validation).
    pub fn type_of(&self, cf: &Crazyflie) -> Option<&CfType> {
        self.types.get(&cf.cf_type)
    }
}

/// The navigation mode and its parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Mode {
    /// Stationary non-concurrent failures.
    Sncf(Sncf),
    /// Time-varying non-cooperative agents on scripted paths.
    Tvnc(Tvnc),
    /// Time-varying cooperative teams.
    Tvc(Tvc),
    /// Stationary obstacle-laden environment.
    Sole(Sole),
}

impl Mode {
    /// `sncf`, `tvnc`, `tvc` or `sole`.
    pub fn name(&self) -> &'static str {
        match self {
            Mode::Sncf(_) => "sncf",
            Mode::Tvnc(_) => "tvnc",
            Mode::Tvc(_) => "tvc",
            Mode::Sole(_) => "sole",
        }
    }

    /// The team sliding speed, m/s.
    pub fn speed_mps(&self) -> f64 {
        match self {
            Mode::Sncf(m) => m.speed_mps,
            Mode::Tvnc(m) => m.speed_mps,
            Mode::Tvc(m) => m.speed_mps,
            Mode::Sole(m) => m.speed_mps,
        }
    }
}

/// SNCF parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sncf {
    /// Sliding speed, m/s (positive, at most the speed limit).
    pub speed_mps: f64,
    /// Constant bulk direction, radians from +x towards +y, world frame.
    pub heading_rad: f64,
    /// Exclusion radius `Delta` around each failed agent, metres (at least 2(eta+mu)).
    pub exclusion_radius_m: f64,
}

/// TVNC parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tvnc {
    /// Sliding speed, m/s.
    pub speed_mps: f64,
    /// Exclusion radius around each non-cooperative agent, metres.
    pub exclusion_radius_m: f64,
}

/// TVC parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tvc {
    /// Sliding speed, m/s.
    pub speed_mps: f64,
    /// Exclusion radius around agents of other teams, metres.
    pub exclusion_radius_m: f64,
    /// Half-width `delta` of the look-ahead box, metres.
    pub delta_m: f64,
    /// Look-ahead steps `n_tau` (at least 1).
    pub n_tau: u32,
    /// Time step `Delta t` of the look-ahead, seconds; the box is `speed * n_tau * dt` long.
    pub dt_s: f64,
}

/// One row of SOLE obstacles sharing a centre ordinate.
#[derive(Debug, Clone, PartialEq)]
pub struct ObstacleRow {
    /// Centre ordinate `Ybar_j`, metres, world frame.
    pub y_m: f64,
    /// The row's obstacles.
    pub obstacles: Vec<Obstacle>,
}

/// SOLE parameters. The flow runs along +x of the world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Sole {
    /// Sliding speed, m/s.
    pub speed_mps: f64,
    /// Grid nodes along each channel (`p`, at least 3).
    pub nodes_along: u32,
    /// Grid nodes across each channel (`n_j`, at least 3).
    pub nodes_across: u32,
    /// Rows bottom to top (strictly increasing `y_m`).
    pub rows: Vec<ObstacleRow>,
}

/// The planner and its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Planner {
    /// The fluid-flow planner, parameters in [`Mode`].
    Flow,
    /// The ORCA baseline.
    Orca(Orca),
}

/// ORCA parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Orca {
    /// Preferred speed, m/s.
    pub speed_mps: f64,
    /// Time horizon for other agents, seconds.
    pub time_horizon_s: f64,
    /// Neighbour search distance, metres.
    pub neighbor_distance_m: f64,
    /// Neighbours considered (at least 1).
    pub max_neighbors: u32,
}

/// Take-off, altitude, landing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Flight {
    /// Flight altitude, metres, world frame (inside the geofence).
    pub altitude_m: f64,
    /// Take-off duration, seconds.
    pub takeoff_duration_s: f64,
    /// Landing duration, seconds.
    pub landing_duration_s: f64,
    /// Distance at which a goal counts as reached, metres.
    pub goal_tolerance_m: f64,
    /// How many Crazyflies may fail to connect: after the connect timeout the flight goes on
    /// without them (they stay on the ground, out of the plan). Below the number of agents.
    pub missing_allowed: u32,
    /// Largest horizontal distance between a Crazyflie's tracked body and its scenario start
    /// before take-off, metres, world frame; farther aborts the flight before any motor spins.
    pub start_tolerance_m: f64,
}

/// Team role.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Planned by the planner.
    Cooperative,
    /// Flies a scripted path from the timeline.
    Noncooperative,
}

/// A team.
#[derive(Debug, Clone, PartialEq)]
pub struct Team {
    /// Unique name.
    pub name: String,
    /// Role.
    pub role: Role,
    /// Indices into [`Scenario::agents`].
    pub members: Vec<usize>,
}

/// One flying agent.
#[derive(Debug, Clone, PartialEq)]
pub struct Agent {
    /// Crazyflie id (key into the fleet).
    pub id: String,
    /// Index into [`Scenario::teams`].
    pub team: usize,
    /// Role of its team.
    pub role: Role,
    /// Start position, metres, world frame (horizontal; altitude from [`Flight`]).
    pub start: Vec2,
    /// Goal, metres, world frame; `None` for non-cooperative agents (their path ends it).
    pub goal: Option<Vec2>,
}

/// What a scripted failure does to an agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailureKind {
    /// Hovers in place.
    Hover,
    /// Lands in place.
    Land,
    /// Stops talking to the station (simulated) until the end.
    RadioSilence,
    /// Motors off.
    Crash,
    /// The battery voltage drops below the type's critical voltage (simulated: a sag).
    BatteryCritical,
    /// The motion-capture system stops seeing the body, for [`Event::duration_s`].
    MocapDropout,
}

/// A scripted failure.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Mission time, seconds (within the duration).
    pub t_s: f64,
    /// Index into [`Scenario::agents`].
    pub agent: usize,
    /// What happens.
    pub kind: FailureKind,
    /// How long it lasts, seconds (only [`FailureKind::MocapDropout`]; `None`: to the end).
    pub duration_s: Option<f64>,
}

/// Mission time `t_s` after `mission_start`, saturating (validated times are finite and
/// non-negative).
fn after(mission_start: Timestamp, t_s: f64) -> Timestamp {
    mission_start.saturating_add(Duration::try_from_secs_f64(t_s).unwrap_or(Duration::MAX))
}

impl Event {
    /// When the event fires, for a mission that started at `mission_start`.
    pub fn at(&self, mission_start: Timestamp) -> Timestamp {
        after(mission_start, self.t_s)
    }
}

/// A non-cooperative agent's scripted path: from its start through the waypoints at constant
/// speed, then holding at the last waypoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Path {
    /// Index into [`Scenario::agents`] (a non-cooperative agent).
    pub agent: usize,
    /// The agent's start position, metres, world frame.
    pub from: Vec2,
    /// Speed along the path, m/s.
    pub speed_mps: f64,
    /// Mission time it starts moving, seconds.
    pub start_s: f64,
    /// Waypoints after the start, metres, world frame (inside the geofence).
    pub waypoints: Vec<Vec2>,
}

impl Path {
    /// Total length from the start through every waypoint, metres.
    pub fn length_m(&self) -> f64 {
        let mut prev = self.from;
        let mut sum = 0.0;
        for w in &self.waypoints {
            sum += prev.distance(*w);
            prev = *w;
        }
        sum
    }

    /// Where the agent should be at mission time `t_s` (seconds): at its start until
    /// `start_s`, then moving at `speed_mps` along the polyline, then at the last waypoint.
    pub fn position_at(&self, t_s: f64) -> Vec2 {
        let mut left = (t_s - self.start_s).max(0.0) * self.speed_mps;
        let mut prev = self.from;
        for w in &self.waypoints {
            let d = prev.distance(*w);
            if left <= d {
                let f = if d > 0.0 { left / d } else { 0.0 };
                return Vec2::new(prev.x + f * (w.x - prev.x), prev.y + f * (w.y - prev.y));
            }
            left -= d;
            prev = *w;
        }
        prev
    }

    /// The path's velocity at mission time `t_s`, m/s, world frame: `speed_mps` along the
    /// segment being flown (the one starting at `t_s` at a waypoint), zero before `start_s`
    /// and after the last waypoint. The feed-forward that goes with [`Path::position_at`].
    pub fn velocity_at(&self, t_s: f64) -> Vec2 {
        if t_s < self.start_s {
            return Vec2::new(0.0, 0.0);
        }
        let mut left = (t_s - self.start_s) * self.speed_mps;
        let mut prev = self.from;
        for w in &self.waypoints {
            let d = prev.distance(*w);
            if left < d && d > 0.0 {
                let k = self.speed_mps / d;
                return Vec2::new(k * (w.x - prev.x), k * (w.y - prev.y));
            }
            left -= d;
            prev = *w;
        }
        Vec2::new(0.0, 0.0)
    }

    /// Mission time at which the last waypoint is reached, seconds.
    pub fn end_s(&self) -> f64 {
        self.start_s + self.length_m() / self.speed_mps
    }

    /// When the agent starts moving, for a mission that started at `mission_start`.
    pub fn starts_at(&self, mission_start: Timestamp) -> Timestamp {
        after(mission_start, self.start_s)
    }
}

/// Scripted events, in time order, and paths.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Timeline {
    /// Failures sorted by time.
    pub events: Vec<Event>,
    /// One path per non-cooperative agent.
    pub paths: Vec<Path>,
}

/// What a failed agent is told.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnFailure {
    /// Hover in place.
    Hover,
    /// Land in place.
    Land,
}

/// What happens at the battery warning voltage (critical always lands).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnBatteryWarning {
    /// Warn and keep flying.
    Warn,
    /// Land the agent.
    Land,
}

/// Safety bounds and health thresholds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Safety {
    /// Tracking error bound `eta`, metres.
    pub eta_m: f64,
    /// Agent radius `mu`, metres.
    pub mu_m: f64,
    /// Speed limit, m/s.
    pub speed_limit_mps: f64,
    /// Separation below which the monitor holds the team, metres (at least 2 mu).
    pub min_separation_m: f64,
    /// Pose age after which it counts as stale, seconds.
    pub mocap_stale_s: f64,
    /// Silence after which the link counts as lost, seconds (below the firmware's 2 s cut-off).
    pub link_loss_s: f64,
    /// Tracking error after which an agent counts as failed, metres (at least eta).
    pub tracking_error_limit_m: f64,
    /// Warn below this mocap rate, Hz.
    pub mocap_rate_min_hz: f64,
    /// Warn above this mocap rate, Hz (above `mocap_rate_min_hz`).
    pub mocap_rate_max_hz: f64,
    /// Warn below this ack rate, fraction in (0, 1].
    pub ack_rate_min: f64,
    /// Warn above this mean round-trip latency of acknowledged unicast packets, seconds.
    pub unicast_latency_max_s: f64,
    /// What a failed agent is told.
    pub on_failure: OnFailure,
    /// What happens at the battery warning voltage.
    pub on_battery_warning: OnBatteryWarning,
    /// Whether the separation layer (`streamline_flow::safety`) keeps the references of every
    /// airborne pair `2 (eta + mu)` apart during the mission, under any planner.
    pub separation_layer: bool,
    /// The layer's barrier gain `gamma`, 1/s.
    pub layer_gamma_per_s: f64,
    /// How far beyond each bound the layer keeps the references, metres (default `eta`): a
    /// measured position within this of its reference still keeps the bound.
    pub layer_margin_m: f64,
    /// Whether the layer keeps healthy references far enough apart that any one of them may
    /// fail without a neighbour deeper than `eta` in its exclusion zone (see
    /// `crate::separation::spacing`).
    pub layer_respace: bool,
}

impl Safety {
    /// The distance two agent centres must keep, `2 (eta + mu)`, metres.
    pub fn separation_bound_m(&self) -> f64 {
        2.0 * (self.eta_m + self.mu_m)
    }
}

/// Setpoint type streamed during the mission.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetpointKind {
    /// Position setpoints.
    Position,
    /// Full-state setpoints.
    FullState,
}

/// What external-pose broadcasts carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExternalPose {
    /// Positions, 4 per packet.
    Position,
    /// Positions and attitudes, 2 per packet.
    Pose,
}

impl ExternalPose {
    /// Agents per broadcast packet (protocol reference §4.6).
    pub fn per_packet(self) -> usize {
        match self {
            ExternalPose::Position => 4,
            ExternalPose::Pose => 2,
        }
    }
}

/// Dongle hardware.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DongleKind {
    /// Crazyradio PA.
    CrazyradioPa,
    /// Crazyradio 2.0.
    Crazyradio2,
}

/// One dongle.
#[derive(Debug, Clone, PartialEq)]
pub struct Dongle {
    /// The URI's dongle part.
    pub dongle: String,
    /// Hardware.
    pub kind: DongleKind,
    /// Crazyradio 2.0 inline mode (only on a Crazyradio 2.0).
    pub inline_mode: bool,
    /// Transfers per second it can carry.
    pub capacity_pps: f64,
}

/// Radio settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Radio {
    /// Setpoint type.
    pub setpoint: SetpointKind,
    /// Setpoint rate per agent, Hz.
    pub setpoint_rate_hz: f64,
    /// External pose content.
    pub external_pose: ExternalPose,
    /// External pose broadcast rate, Hz.
    pub external_pose_rate_hz: f64,
    /// Copies of each external-pose broadcast (at least 1).
    pub pose_repeats: u32,
    /// Copies of each broadcast command such as take-off (at least 1).
    pub command_repeats: u32,
    /// Polling rate per agent, Hz.
    pub poll_rate_hz: f64,
    /// Dongles used by the scenario's radio agents.
    pub dongles: Vec<Dongle>,
    /// Estimated load per dongle, all within capacity.
    pub budget: Vec<DongleBudget>,
}

/// Dry-run settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Simulation {
    /// Random seed.
    pub seed: u64,
    /// Uplink packet loss, fraction in [0, 1).
    pub packet_loss_ratio: f64,
    /// Ack loss, fraction in [0, 1).
    pub ack_loss_ratio: f64,
    /// Mocap noise standard deviation, metres.
    pub mocap_noise_m: f64,
    /// Mocap latency, seconds.
    pub mocap_latency_s: f64,
    /// Mocap frame dropout, fraction in [0, 1).
    pub mocap_dropout_ratio: f64,
    /// Mocap rate, Hz.
    pub mocap_rate_hz: f64,
}

/// Where live flights get poses: a motion-capture source URI (the `streamline-mocap` URI
/// grammar; only its scheme is checked here) and the frame transform applied to it. Tracker
/// names are the fleet's rigid-body names.
#[derive(Debug, Clone, PartialEq)]
pub struct Mocap {
    /// `vrpn://HOST[:PORT]`, `natnet://HOST[?...]` or `replay://FILE`, as written.
    pub source: String,
    /// Conversion of the source's frame into the station's (z up), default z up.
    pub transform: FrameTransform,
}

/// A validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub(crate) name: String,
    pub(crate) file: String,
    pub(crate) description: Option<String>,
    pub(crate) duration_s: f64,
    pub(crate) mode: Mode,
    pub(crate) planner: Planner,
    pub(crate) fleet: Fleet,
    pub(crate) arena: Box3,
    pub(crate) geofence: Box3,
    pub(crate) flight: Flight,
    pub(crate) teams: Vec<Team>,
    pub(crate) agents: Vec<Agent>,
    pub(crate) timeline: Timeline,
    pub(crate) safety: Safety,
    pub(crate) radio: Radio,
    pub(crate) simulation: Simulation,
    pub(crate) params: Vec<(String, f64)>,
    pub(crate) mocap: Option<Mocap>,
    pub(crate) packed_ids: Vec<u8>,
    pub(crate) params_override: bool,
}

impl Scenario {
    /// Short name (the `name` key, or the file stem).
    pub fn name(&self) -> &str {
        &self.name
    }
    /// The scenario file as named by the caller.
    pub fn file(&self) -> &str {
        &self.file
    }
    /// Free text.
    pub fn description(&self) -> Option<&str> {
        self.description.as_deref()
    }
    /// Mission length after take-off, seconds.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }
    /// When the mission ends, for a mission that started at `mission_start`.
    pub fn mission_end(&self, mission_start: Timestamp) -> Timestamp {
        after(mission_start, self.duration_s)
    }
    /// Mode and its parameters.
    pub fn mode(&self) -> &Mode {
        &self.mode
    }
    /// Planner.
    pub fn planner(&self) -> &Planner {
        &self.planner
    }
    /// The fleet (all of it; [`Scenario::agents`] are the ones flying).
    pub fn fleet(&self) -> &Fleet {
        &self.fleet
    }
    /// Arena, metres, world frame.
    pub fn arena(&self) -> &Box3 {
        &self.arena
    }
    /// Geofence, metres, world frame (inside the arena).
    pub fn geofence(&self) -> &Box3 {
        &self.geofence
    }
    /// Flight settings.
    pub fn flight(&self) -> &Flight {
        &self.flight
    }
    /// Teams.
    pub fn teams(&self) -> &[Team] {
        &self.teams
    }
    /// Flying agents, team by team in member order.
    pub fn agents(&self) -> &[Agent] {
        &self.agents
    }
    /// How far team `team`'s goal formation is from a translation of its start formation:
    /// the largest distance between an agent's displacement (goal minus start) and the team's
    /// mean displacement, metres. Zero when a uniform flow could carry the whole team to its
    /// goals (planner notes §2.7); `None` for a team without goals or out of range.
    pub fn formation_deviation_m(&self, team: usize) -> Option<f64> {
        let t = self.teams.get(team)?;
        let moves: Vec<Vec2> = t
            .members
            .iter()
            .filter_map(|&i| self.agents.get(i))
            .filter_map(|a| a.goal.map(|g| Vec2::new(g.x - a.start.x, g.y - a.start.y)))
            .collect();
        if moves.is_empty() {
            return None;
        }
        let n = moves.len() as f64;
        let mean = Vec2::new(
            moves.iter().map(|m| m.x).sum::<f64>() / n,
            moves.iter().map(|m| m.y).sum::<f64>() / n,
        );
        Some(moves.iter().map(|m| m.distance(mean)).fold(0.0, f64::max))
    }

    /// Index of an agent by Crazyflie id.
    pub fn agent_index(&self, id: &str) -> Option<usize> {
        self.agents.iter().position(|a| a.id == id)
    }
    /// Timeline.
    pub fn timeline(&self) -> &Timeline {
        &self.timeline
    }
    /// Safety.
    pub fn safety(&self) -> &Safety {
        &self.safety
    }
    /// Radio.
    pub fn radio(&self) -> &Radio {
        &self.radio
    }
    /// Simulation.
    pub fn simulation(&self) -> &Simulation {
        &self.simulation
    }
    /// Crazyflie parameters to set on every agent before take-off, `(group.name, value)`
    /// sorted by name; checked against each Crazyflie's parameter TOC at flight time.
    pub fn params(&self) -> &[(String, f64)] {
        &self.params
    }
    /// Whether `[params]` says `override = true`: only then may [`Scenario::params`] name a
    /// parameter the station sets itself (`commander.enHighLevel`, `stabilizer.estimator`,
    /// `stabilizer.controller`).
    pub fn params_override(&self) -> bool {
        self.params_override
    }
    /// Each agent's id in packed external-pose broadcasts, in agent order, all distinct: the
    /// last byte of its radio address, or for a `udp://` agent its position + 1 (the address
    /// `sim serve --scenario` gives it). Dry runs and live flights broadcast poses with these.
    pub fn packed_ids(&self) -> &[u8] {
        &self.packed_ids
    }
    /// The live flights' mocap source (`[mocap]`), if the scenario names one.
    pub fn mocap(&self) -> Option<&Mocap> {
        self.mocap.as_ref()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path() -> Path {
        Path {
            agent: 0,
            from: Vec2::new(0.0, 0.0),
            speed_mps: 0.5,
            start_s: 2.0,
            waypoints: vec![Vec2::new(1.0, 0.0), Vec2::new(1.0, 2.0)],
        }
    }

    #[test]
    fn path_positions_follow_the_polyline_at_speed() {
        let p = path();
        assert_eq!(p.length_m(), 3.0);
        assert_eq!(p.end_s(), 8.0);
        assert_eq!(p.position_at(0.0), Vec2::new(0.0, 0.0));
        assert_eq!(p.position_at(2.0), Vec2::new(0.0, 0.0));
        assert_eq!(p.position_at(3.0), Vec2::new(0.5, 0.0));
        assert_eq!(p.position_at(6.0), Vec2::new(1.0, 1.0));
        assert_eq!(p.position_at(100.0), Vec2::new(1.0, 2.0));
    }

    #[test]
    fn path_velocity_is_the_feed_forward_of_its_positions() {
        let p = path();
        assert_eq!(p.velocity_at(1.0), Vec2::new(0.0, 0.0), "not started");
        assert_eq!(p.velocity_at(2.0), Vec2::new(0.5, 0.0), "leaving the start");
        assert_eq!(p.velocity_at(3.0), Vec2::new(0.5, 0.0));
        assert_eq!(
            p.velocity_at(4.0),
            Vec2::new(0.0, 0.5),
            "at the corner: the next leg"
        );
        assert_eq!(p.velocity_at(7.9), Vec2::new(0.0, 0.5));
        assert_eq!(p.velocity_at(8.0), Vec2::new(0.0, 0.0), "arrived");
        // Consistent with the positions: a finite difference inside each leg.
        for t in [2.5, 3.7, 5.0, 7.0] {
            let (a, b) = (p.position_at(t), p.position_at(t + 1e-3));
            let v = p.velocity_at(t);
            assert!(((b.x - a.x) / 1e-3 - v.x).abs() < 1e-9, "{t}");
            assert!(((b.y - a.y) / 1e-3 - v.y).abs() < 1e-9, "{t}");
        }
    }

    #[test]
    fn times_are_offsets_from_the_mission_start() {
        let start = Timestamp::from_millis(1500);
        assert_eq!(path().starts_at(start), Timestamp::from_millis(3500));
        let e = Event {
            t_s: 0.25,
            agent: 0,
            kind: FailureKind::Crash,
            duration_s: None,
        };
        assert_eq!(e.at(start), Timestamp::from_millis(1750));
        let huge = Event {
            t_s: f64::MAX,
            agent: 0,
            kind: FailureKind::Crash,
            duration_s: None,
        };
        assert!(huge.at(start) > Timestamp::from_millis(1_000_000_000));
    }
}
