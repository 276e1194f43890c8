//! Phase one: the files exactly as written. Every struct denies unknown keys; units are in the
//! key names. Nothing here is checked beyond types; the validation pass in [`super::parse_scenario`] does the rest.

use std::collections::BTreeMap;
use std::fmt;

use serde::Deserialize;
use serde::de::{self, Deserializer, IgnoredAny, SeqAccess, Visitor};

/// Exactly `N` numbers. serde's arrays stop reading after `N` elements and TOML then ignores
/// the rest, so `[-2.5, 2.5, 99]` would pass as `[-2.5, 2.5]`: this counts every element
/// (of any type) and refuses any other length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fixed<const N: usize>(pub [f64; N]);

impl<const N: usize> std::ops::Deref for Fixed<N> {
    type Target = [f64; N];
    fn deref(&self) -> &[f64; N] {
        &self.0
    }
}

impl<'de, const N: usize> Deserialize<'de> for Fixed<N> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Exact<const N: usize>;
        impl<'de, const N: usize> Visitor<'de> for Exact<N> {
            type Value = Fixed<N>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "exactly {N} numbers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Fixed<N>, A::Error> {
                let mut out = [0.0; N];
                for (i, slot) in out.iter_mut().enumerate() {
                    *slot = seq
                        .next_element()?
                        .ok_or_else(|| de::Error::invalid_length(i, &self))?;
                }
                let mut n = N;
                while seq.next_element::<IgnoredAny>()?.is_some() {
                    n += 1;
                }
                if n == N {
                    Ok(Fixed(out))
                } else {
                    Err(de::Error::invalid_length(n, &self))
                }
            }
        }
        d.deserialize_seq(Exact::<N>)
    }
}

/// `[x, y]`, metres, world frame.
pub type RawXy = Fixed<2>;

/// A fleet file (`config/fleet.toml`), or the inline `[fleet]` of a scenario.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawFleet {
    /// Crazyflie types by name.
    #[serde(default)]
    pub types: BTreeMap<String, RawCfType>,
    /// The Crazyflies.
    #[serde(default)]
    pub crazyflies: Vec<RawCrazyflie>,
}

/// A Crazyflie type (Crazyswarm2's `robot_types`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawCfType {
    /// Free text.
    pub description: Option<String>,
    /// Battery warning voltage, volts.
    pub battery_warning_v: f64,
    /// Battery critical voltage, volts.
    pub battery_critical_v: f64,
}

/// One Crazyflie (Crazyswarm2's `robots` entry).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawCrazyflie {
    /// Name used everywhere else (`cf4`).
    pub id: String,
    /// `radio://...` or `udp://...`.
    pub uri: String,
    /// Rigid-body name in the motion-capture system; defaults to `id`.
    pub rigid_body: Option<String>,
    /// Where it sits before take-off, `[x, y, z]` metres, world frame.
    pub initial_position_m: Fixed<3>,
    /// Key of `types`.
    #[serde(rename = "type")]
    pub cf_type: String,
    /// Whether it may be used (default true).
    pub enabled: Option<bool>,
}

/// A scenario file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawScenario {
    /// Short name; defaults to the file name.
    pub name: Option<String>,
    /// Free text.
    pub description: Option<String>,
    /// Mission length after take-off, seconds.
    pub duration_s: f64,
    /// `sncf`, `tvnc`, `tvc` or `sole`.
    pub mode: RawMode,
    /// `flow` (default) or `orca`.
    pub planner: Option<RawPlanner>,
    /// Fleet file or inline fleet.
    pub fleet: RawFleetRef,
    /// Arena box.
    pub arena: RawBox,
    /// Geofence box (defaults to the arena).
    pub geofence: Option<RawBox>,
    /// Take-off, altitude, landing.
    pub flight: RawFlight,
    /// Teams.
    #[serde(default)]
    pub teams: Vec<RawTeam>,
    /// SNCF parameters.
    pub sncf: Option<RawSncf>,
    /// TVNC parameters.
    pub tvnc: Option<RawTvnc>,
    /// TVC parameters.
    pub tvc: Option<RawTvc>,
    /// SOLE parameters.
    pub sole: Option<RawSole>,
    /// ORCA parameters.
    pub orca: Option<RawOrca>,
    /// Scripted events and non-cooperative paths.
    #[serde(default)]
    pub timeline: RawTimeline,
    /// Safety bounds.
    pub safety: RawSafety,
    /// Radio settings.
    #[serde(default)]
    pub radio: RawRadio,
    /// Dry-run settings.
    #[serde(default)]
    pub simulation: RawSimulation,
    /// The motion-capture source of live flights.
    pub mocap: Option<RawMocap>,
    /// Crazyflie parameters to set before take-off: `"group.name" = value`, or per group
    /// (`[params.group]`, `group.name = value`); `override = true` to replace the station's own.
    #[serde(default)]
    pub params: BTreeMap<String, RawParam>,
}

/// One entry of `[params]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum RawParam {
    /// `"group.name" = value`.
    Value(f64),
    /// `[params.group]`: `name = value`.
    Group(BTreeMap<String, f64>),
    /// `override = true`: the file means to replace the station's own settings.
    Flag(bool),
}

/// The navigation mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawMode {
    /// Stationary non-concurrent failures.
    Sncf,
    /// Time-varying non-cooperative.
    Tvnc,
    /// Time-varying cooperative.
    Tvc,
    /// Stationary obstacle-laden environment.
    Sole,
}

/// The planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawPlanner {
    /// Fluid-flow planner.
    Flow,
    /// ORCA baseline.
    Orca,
}

/// `[fleet]`: either `file` or inline `types`/`crazyflies`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawFleetRef {
    /// Path relative to the scenario file.
    pub file: Option<String>,
    /// Inline types.
    pub types: Option<BTreeMap<String, RawCfType>>,
    /// Inline Crazyflies.
    pub crazyflies: Option<Vec<RawCrazyflie>>,
}

/// An axis-aligned box, metres, world frame.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawBox {
    /// `[min, max]` x, metres.
    pub x_m: Fixed<2>,
    /// `[min, max]` y, metres.
    pub y_m: Fixed<2>,
    /// `[min, max]` z, metres.
    pub z_m: Fixed<2>,
}

/// `[flight]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawFlight {
    /// Flight altitude, metres.
    pub altitude_m: f64,
    /// Take-off duration, seconds.
    pub takeoff_duration_s: Option<f64>,
    /// Landing duration, seconds.
    pub landing_duration_s: Option<f64>,
    /// Distance at which a goal counts as reached, metres.
    pub goal_tolerance_m: Option<f64>,
    /// Crazyflies that may fail to connect, the flight going on without them (default 0).
    pub missing_allowed: Option<u32>,
    /// Largest distance between a tracked body and its start before take-off, metres.
    pub start_tolerance_m: Option<f64>,
}

/// Team role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawRole {
    /// Planned by the planner.
    Cooperative,
    /// Flies a scripted path.
    Noncooperative,
}

/// `[[teams]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTeam {
    /// Team name.
    pub name: String,
    /// Role (default cooperative).
    pub role: Option<RawRole>,
    /// Crazyflie ids.
    pub members: Vec<String>,
    /// Start positions, one per member (default: the fleet's initial positions).
    pub starts_m: Option<Vec<RawXy>>,
    /// Goals, one per member.
    pub goals_m: Option<Vec<RawXy>>,
}

/// `[sncf]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSncf {
    /// Sliding speed, m/s.
    pub speed_mps: f64,
    /// Bulk direction, degrees from +x towards +y.
    pub heading_deg: f64,
    /// Exclusion radius around failed agents, metres.
    pub exclusion_radius_m: f64,
}

/// `[tvnc]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTvnc {
    /// Sliding speed, m/s.
    pub speed_mps: f64,
    /// Exclusion radius around non-cooperative agents, metres.
    pub exclusion_radius_m: f64,
}

/// `[tvc]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTvc {
    /// Sliding speed, m/s.
    pub speed_mps: f64,
    /// Exclusion radius around other teams' agents, metres.
    pub exclusion_radius_m: f64,
    /// Half-width of the look-ahead box, metres.
    pub delta_m: f64,
    /// Look-ahead steps.
    pub n_tau: u32,
    /// Time step of the look-ahead, seconds.
    pub dt_s: f64,
}

/// `[sole]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSole {
    /// Sliding speed, m/s.
    pub speed_mps: f64,
    /// Grid nodes along each channel (the paper's `p`).
    pub nodes_along: u32,
    /// Grid nodes across each channel (the paper's `n_j`).
    pub nodes_across: u32,
    /// Obstacle rows, bottom to top.
    #[serde(default)]
    pub rows: Vec<RawRow>,
}

/// `[[sole.rows]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRow {
    /// Centre ordinate of the row, metres.
    pub y_m: f64,
    /// Axis-aligned rectangles centred on the row.
    #[serde(default)]
    pub rectangles: Vec<RawRect>,
    /// Diamonds (rhombi with axis-aligned diagonals) centred on the row.
    #[serde(default)]
    pub diamonds: Vec<RawRect>,
    /// Circles centred on the row.
    #[serde(default)]
    pub circles: Vec<RawCircle>,
    /// Polygons whose centroid lies on the row.
    #[serde(default)]
    pub polygons: Vec<RawPolygon>,
}

/// A rectangle or diamond footprint.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRect {
    /// Centre x, metres.
    pub x_m: f64,
    /// Extent along x, metres.
    pub width_m: f64,
    /// Extent along y, metres.
    pub height_m: f64,
}

/// A circle footprint.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawCircle {
    /// Centre x, metres.
    pub x_m: f64,
    /// Radius, metres.
    pub radius_m: f64,
}

/// A polygon footprint.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPolygon {
    /// Vertices `[x, y]`, metres, world frame, in order.
    pub vertices_m: Vec<RawXy>,
}

/// `[orca]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawOrca {
    /// Preferred speed, m/s.
    pub speed_mps: f64,
    /// Time horizon for other agents, seconds.
    pub time_horizon_s: f64,
    /// Neighbour search distance, metres.
    pub neighbor_distance_m: f64,
    /// Neighbours considered.
    pub max_neighbors: u32,
}

/// `[timeline]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTimeline {
    /// Scripted failures.
    #[serde(default)]
    pub events: Vec<RawEvent>,
    /// Non-cooperative paths.
    #[serde(default)]
    pub paths: Vec<RawPath>,
}

/// What a scripted failure does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawEventKind {
    /// Hover in place.
    Hover,
    /// Land in place.
    Land,
    /// Stop talking to the station.
    RadioSilence,
    /// Motors off.
    Crash,
    /// The battery voltage drops below the type's critical voltage.
    BatteryCritical,
    /// The motion-capture system stops seeing the body.
    MocapDropout,
}

/// `[[timeline.events]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawEvent {
    /// Time after the mission starts, seconds.
    pub t_s: f64,
    /// Crazyflie id.
    pub agent: String,
    /// What happens.
    pub kind: RawEventKind,
    /// How long it lasts, seconds (`mocap_dropout` only; default: to the end).
    pub duration_s: Option<f64>,
}

/// `[[timeline.paths]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPath {
    /// Crazyflie id (of a non-cooperative team).
    pub agent: String,
    /// Speed along the path, m/s.
    pub speed_mps: f64,
    /// When it starts moving, seconds after the mission starts (default 0).
    pub start_s: Option<f64>,
    /// Waypoints after the start position, metres, world frame.
    pub waypoints_m: Vec<RawXy>,
}

/// What to do with a failed agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawOnFailure {
    /// Hover in place.
    Hover,
    /// Land in place.
    Land,
}

/// What to do at the battery warning voltage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawOnBatteryWarning {
    /// Warn and keep flying.
    Warn,
    /// Land the agent.
    Land,
}

/// `[safety]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSafety {
    /// Tracking error bound, metres.
    pub eta_m: f64,
    /// Agent radius, metres.
    pub mu_m: f64,
    /// Speed limit, m/s.
    pub speed_limit_mps: f64,
    /// Separation below which the monitor holds the team, metres.
    pub min_separation_m: f64,
    /// Pose age after which it is stale, seconds.
    pub mocap_stale_s: Option<f64>,
    /// Silence after which the link counts as lost, seconds.
    pub link_loss_s: Option<f64>,
    /// Tracking error after which an agent counts as failed, metres.
    pub tracking_error_limit_m: Option<f64>,
    /// Warn below this mocap rate, Hz.
    pub mocap_rate_min_hz: Option<f64>,
    /// Warn above this mocap rate, Hz.
    pub mocap_rate_max_hz: Option<f64>,
    /// Warn below this ack rate (fraction).
    pub ack_rate_min: Option<f64>,
    /// Warn above this mean unicast round-trip latency, seconds.
    pub unicast_latency_max_s: Option<f64>,
    /// What a failed agent is told.
    pub on_failure: Option<RawOnFailure>,
    /// What happens at the battery warning voltage.
    pub on_battery_warning: Option<RawOnBatteryWarning>,
    /// Whether the separation layer acts under the planner.
    pub separation_layer: Option<bool>,
    /// The layer's barrier gain, 1/s.
    pub layer_gamma_per_s: Option<f64>,
    /// The layer's margin for tracking error, metres.
    pub layer_margin_m: Option<f64>,
    /// Whether the layer keeps healthy agents far enough apart that a failure leaves no
    /// neighbour deep in its zone.
    pub layer_respace: Option<bool>,
}

/// Setpoint type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawSetpoint {
    /// Position setpoints.
    Position,
    /// Full-state setpoints.
    FullState,
}

/// What the external-pose broadcasts carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawExternalPose {
    /// Positions only (4 per packet).
    Position,
    /// Position and attitude (2 per packet).
    Pose,
}

/// Dongle hardware.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawDongleKind {
    /// Crazyradio PA.
    CrazyradioPa,
    /// Crazyradio 2.0.
    Crazyradio2,
}

/// `[[radio.dongles]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDongle {
    /// The URI's dongle part: an index (`0`) or a serial.
    pub dongle: String,
    /// Hardware.
    pub kind: RawDongleKind,
    /// Crazyradio 2.0 inline mode.
    pub inline_mode: Option<bool>,
    /// Packets per second this dongle can carry, overriding the default for its kind.
    pub capacity_pps: Option<f64>,
}

/// `[radio]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRadio {
    /// Setpoint type.
    pub setpoint: Option<RawSetpoint>,
    /// Setpoint rate per agent, Hz.
    pub setpoint_rate_hz: Option<f64>,
    /// External pose content.
    pub external_pose: Option<RawExternalPose>,
    /// External pose broadcast rate, Hz.
    pub external_pose_rate_hz: Option<f64>,
    /// Times each external-pose broadcast is sent.
    pub pose_repeats: Option<u32>,
    /// Times each broadcast command (take-off, land) is sent.
    pub command_repeats: Option<u32>,
    /// Polling rate per agent when nothing else is sent, Hz.
    pub poll_rate_hz: Option<f64>,
    /// Dongles.
    #[serde(default)]
    pub dongles: Vec<RawDongle>,
}

/// `[simulation]`.
#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSimulation {
    /// Seed.
    pub seed: Option<u64>,
    /// Uplink loss, fraction.
    pub packet_loss_ratio: Option<f64>,
    /// Ack loss, fraction.
    pub ack_loss_ratio: Option<f64>,
    /// Mocap noise standard deviation, metres.
    pub mocap_noise_m: Option<f64>,
    /// Mocap latency, seconds.
    pub mocap_latency_s: Option<f64>,
    /// Mocap frame dropout, fraction.
    pub mocap_dropout_ratio: Option<f64>,
    /// Mocap rate, Hz.
    pub mocap_rate_hz: Option<f64>,
}

/// `[mocap]`: where live flights get poses.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawMocap {
    /// Source URI: `vrpn://...`, `natnet://...` or `replay://...`.
    pub source: Option<String>,
    /// Frame transform of the source (`z-up`, `y-up`).
    pub transform: Option<String>,
}
