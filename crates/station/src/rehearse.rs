//! A plan-only rehearsal of a scenario: the planner flies the mission on virtual time with
//! perfect tracking (every agent is where it was told to be), scripted failures and
//! non-cooperative paths included. `streamline check` uses it to report, before anything
//! flies, the Theorem 1 certificate at every replan, the closest approaches the plan itself
//! makes, and whether every goal is reached. It proves nothing about tracking: the flight's
//! own monitor does that with measured positions.
//!
//! What the station does at a goal, and so what "reached" means here:
//! - The flow planners (SNCF's final approach once an agent is clear of the failed agents,
//!   TVNC, TVC) and ORCA steer to the goals themselves (`Phase::Arrived`) and keep arrived
//!   agents in their plan (TVNC/TVC wrap them as small discs, SNCF approaches clear them,
//!   ORCA avoids them), so every agent stays in the planner's input to the end.
//! - SOLE has no goals: its agents slide along grid lines, which run on past any goal. The
//!   station ends each agent's grid line where it crosses the goal line (through the goal,
//!   across +x) and holds it there; the team keeps flying.
//! - A goal counts as reached when the agent ends within `flight.goal_tolerance_m` of it;
//!   passing through the tolerance disc and leaving it again does not count.
//! - Every planned position must stay inside the geofence.

use std::collections::BTreeMap;
use std::time::Duration;

use streamline_core::Timestamp;
use streamline_flow::{
    AgentId, Certificate, FlowConfig, GoalOptions, OrcaOptions, OrcaPlanner, Phase, Plan,
    PlanError, PlanInput, Planner as FlowPlanner, Point3, Shaper, ShapingOptions, SingularAgent,
    SncfPlanner, TeamAgent, TeamId, TeamInput, TvcOptions, TvcPlanner, TvncPlanner, Warning,
};
use thiserror::Error;

use crate::config::{Box3, Mode, Planner, Role, Scenario, Vec2};
use crate::separation::{LayerSummary, Separation};

/// Which planner a rehearsal or a flight uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlannerChoice {
    /// As the scenario says.
    Scenario,
    /// The fluid-flow planner of the scenario's mode.
    Flow,
    /// The ORCA baseline.
    Orca,
}

/// Why a rehearsal could not run.
#[derive(Debug, Error)]
pub enum RehearseError {
    /// This mode has no planner wired to the station yet.
    #[error("mode {0} cannot be rehearsed yet: its planner is not wired to the station")]
    Unsupported(&'static str),
    /// The SOLE map could not be built (pinched channel, folded cell, no convergence, ...).
    #[error("the SOLE map cannot be built: {0}")]
    Sole(#[from] streamline_flow::sole::SoleError),
    /// The planner refused its input.
    #[error("planner error at t = {t_s:.2} s: {error}")]
    Planner {
        /// mission time, seconds
        t_s: f64,
        /// the planner's error
        error: PlanError,
    },
    /// The separation layer could not be set up, or refused its input.
    #[error("separation layer: {0}")]
    Layer(#[from] streamline_flow::SafetyError),
}

/// The closest two agents came, and when.
#[derive(Debug, Clone, PartialEq)]
pub struct Closest {
    /// Distance between centres, metres (horizontal); for singular agents, the distance minus
    /// the exclusion radius.
    pub distance_m: f64,
    /// Mission time, seconds.
    pub t_s: f64,
    /// One agent (Crazyflie id).
    pub a: String,
    /// The other (Crazyflie id).
    pub b: String,
}

/// The smallest margin of a planned position inside the geofence.
#[derive(Debug, Clone, PartialEq)]
pub struct FenceMargin {
    /// Horizontal distance to the nearest geofence side, metres (negative: outside).
    pub margin_m: f64,
    /// Mission time, seconds.
    pub t_s: f64,
    /// The agent (Crazyflie id).
    pub agent: String,
}

/// How one cooperative agent ended relative to its goal.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalOutcome {
    /// The agent (Crazyflie id).
    pub agent: String,
    /// Mission time it last entered the tolerance disc and stayed there, seconds; `None` if it
    /// did not end inside it.
    pub reached_s: Option<f64>,
    /// Horizontal distance from its goal at the end, metres.
    pub final_miss_m: f64,
    /// Where it ended, `[x, y]`, metres, world frame.
    pub final_m: [f64; 2],
    /// The failed agent (Crazyflie id) whose exclusion zone holds the goal, strictly inside
    /// `Delta` of where it failed, when the goal was not reached: no agent reaches such a goal
    /// without entering the zone, so the planner stops on the zone's margin.
    pub blocked_by: Option<String>,
}

/// A certificate issued at a replan.
#[derive(Debug, Clone, PartialEq)]
pub struct Replan {
    /// Mission time, seconds.
    pub t_s: f64,
    /// Team name.
    pub team: String,
    /// The certificate.
    pub certificate: Certificate,
}

/// What the rehearsal found.
#[derive(Debug, Clone, PartialEq)]
pub struct Rehearsal {
    /// Planner used: `flow` or `orca`.
    pub planner: &'static str,
    /// Ticks planned.
    pub ticks: u64,
    /// Mission time planned, seconds (stops early when every goal is reached).
    pub duration_s: f64,
    /// Closest approach of two agents of one team, both healthy.
    pub cooperative: Option<Closest>,
    /// Closest approach of two healthy agents of different cooperative teams (TVC), centre to
    /// centre; held to the same `2 (eta + mu)` as teammates, since each team only wraps the
    /// other while the look-ahead boxes see it.
    pub cross_team: Option<Closest>,
    /// Closest approach of a cooperative agent to a singular agent's exclusion circle
    /// (negative: inside it).
    pub to_singular: Option<Closest>,
    /// Every certificate issued at a replan.
    pub replans: Vec<Replan>,
    /// Whether the certificates are a requirement: Theorem 1 covers the stationary field of
    /// SNCF; with moving singular agents (TVNC, TVC) no theorem holds between replans (notes
    /// §2.8), so there they are reported and the separations decide. With the separation
    /// layer on, its barrier conditions are the guarantee and the certificate is the flow's
    /// own argument, reported beside what the layer did: the separations decide there too.
    pub certificates_required: bool,
    /// Per cooperative agent, mission time its goal was reached, `None` if never.
    pub goals: Vec<(String, Option<f64>)>,
    /// Per cooperative agent that did not fail, where it ended relative to its goal.
    pub goal_outcomes: Vec<GoalOutcome>,
    /// Smallest margin of any planned position inside the geofence.
    pub fence: Option<FenceMargin>,
    /// Largest Newton iteration count of any tick.
    pub newton_max: u32,
    /// Warnings by kind, counted over all ticks.
    pub warnings: BTreeMap<&'static str, u64>,
    /// The separation the plan must keep, `2 (eta + mu)`, metres.
    pub required_m: f64,
    /// SOLE: mesh quality and the agents' line clearances, as of the first tick.
    pub sole: Option<streamline_flow::SoleDiagnostics>,
    /// What the separation layer did (`None` when `safety.separation_layer = false`); the
    /// separations above are those of the references it let through.
    pub layer: Option<LayerSummary>,
}

impl Rehearsal {
    /// True when the plan keeps every bound, every certificate passes and every goal is met
    /// (or lies inside a failed agent's zone, where no careful plan can take it).
    pub fn may_fly(&self) -> bool {
        self.cooperative
            .as_ref()
            .is_none_or(|c| c.distance_m >= self.required_m - 1e-9)
            && self
                .cross_team
                .as_ref()
                .is_none_or(|c| c.distance_m >= self.required_m - 1e-9)
            && self
                .to_singular
                .as_ref()
                .is_none_or(|c| c.distance_m >= 0.0)
            && self.fence.as_ref().is_none_or(|f| f.margin_m >= 0.0)
            && (!self.certificates_required || self.replans.iter().all(|r| r.certificate.passed))
            && self
                .goal_outcomes
                .iter()
                .all(|g| g.reached_s.is_some() || g.blocked_by.is_some())
            && self
                .sole
                .as_ref()
                .is_none_or(|d| d.min_clearance_m >= d.required_clearance_m - 1e-9)
    }
}

/// Short snake-case name of a planner warning, for counts and records.
pub fn warning_kind(w: &Warning) -> &'static str {
    match w {
        Warning::Nudged { .. } => "nudged",
        Warning::InsideZone { .. } => "inside_zone",
        Warning::SpeedLimited { .. } => "speed_limited",
        Warning::NewtonFailed { .. } => "newton_failed",
        Warning::StepRejected { .. } => "step_rejected",
        Warning::FieldFailed { .. } => "field_failed",
        Warning::Merged { .. } => "merged",
        Warning::CertificateFailed { .. } => "certificate_failed",
        Warning::TrackingError { .. } => "tracking_error",
        Warning::Separation { .. } => "separation",
        Warning::SingularNotWrapped { .. } => "singular_not_wrapped",
        Warning::SoleStepFailed { .. } => "sole_step_failed",
    }
}

/// A parameter written to every flying Crazyflie before take-off.
#[derive(Debug, Clone, PartialEq)]
pub struct WrittenParam {
    /// `group.name`.
    pub name: String,
    /// The value written.
    pub value: f64,
    /// Whether the scenario's `[params]` asks for it (else the station sets it itself).
    pub from_scenario: bool,
    /// The station's own value it replaces (`override = true`), if any.
    pub replaces: Option<f64>,
}

/// What the params phase of a flight of `s` writes, in order: the station's own settings
/// ([`crate::flight::FLIGHT_PARAMS`], and with full-state setpoints
/// [`crate::flight::FULL_STATE_CONTROLLER`]) that the scenario does not replace, then the
/// scenario's `[params]`. The same selection as the flight's, so `check` shows what flies.
pub fn written_params(s: &Scenario) -> Vec<WrittenParam> {
    use crate::config::SetpointKind;
    use crate::flight::{FLIGHT_PARAMS, FULL_STATE_CONTROLLER};
    let controller =
        (s.radio().setpoint == SetpointKind::FullState).then_some(FULL_STATE_CONTROLLER);
    let ours: Vec<(&str, f64)> = FLIGHT_PARAMS.iter().copied().chain(controller).collect();
    let mut out: Vec<WrittenParam> = ours
        .iter()
        .filter(|(n, _)| !s.params().iter().any(|(m, _)| m == n))
        .map(|(n, v)| WrittenParam {
            name: (*n).to_string(),
            value: *v,
            from_scenario: false,
            replaces: None,
        })
        .collect();
    out.extend(s.params().iter().map(|(n, v)| WrittenParam {
        name: n.clone(),
        value: *v,
        from_scenario: true,
        replaces: ours.iter().find(|(m, _)| m == n).map(|(_, v)| *v),
    }));
    out
}

/// The flow settings a scenario implies.
pub fn flow_config(s: &Scenario) -> FlowConfig {
    let safety = s.safety();
    FlowConfig {
        speed_mps: s.mode().speed_mps(),
        speed_limit_mps: safety.speed_limit_mps,
        tracking_error_m: safety.eta_m,
        agent_radius_m: safety.mu_m,
        nudge_margin_m: safety.eta_m + safety.mu_m,
        escape_margin_m: safety.eta_m + safety.mu_m,
        ..FlowConfig::default()
    }
}

/// The limits of the reference the station flies (`streamline_flow::shaping`): the default
/// acceleration limit, and the scenario's speed limit. The flight loop and the rehearsal use
/// the same, so what `check` measures is what flies.
pub fn shaping_options(s: &Scenario) -> ShapingOptions {
    ShapingOptions {
        max_speed_mps: s.safety().speed_limit_mps,
        ..ShapingOptions::default()
    }
}

/// `orca` or `flow`: the planner `choice` picks for `s`.
pub fn planner_name(s: &Scenario, choice: PlannerChoice) -> &'static str {
    match (choice, s.planner()) {
        (PlannerChoice::Orca, _) | (PlannerChoice::Scenario, Planner::Orca(_)) => "orca",
        _ => "flow",
    }
}

/// The direction whose goal line ends an agent's path, for planners that slide agents along
/// grid lines and ignore goals: SOLE's +x. The station holds such an agent once its planned
/// position crosses the line through its goal, across this direction. `None` for planners
/// that steer to goals themselves (SNCF's final approach, TVNC, TVC, ORCA).
pub fn goal_line_heading(s: &Scenario) -> Option<(f64, f64)> {
    match s.mode() {
        Mode::Sole(_) => Some((1.0, 0.0)),
        _ => None,
    }
}

/// Whether `position` has crossed the goal line through `goal` across `heading`.
pub fn past_goal_line(position: Point3, goal: Vec2, heading: (f64, f64)) -> bool {
    (position.x - goal.x) * heading.0 + (position.y - goal.y) * heading.1 >= 0.0
}

/// Whether a measured horizontal position `(x, y)` (metres, world frame) is at `goal` within
/// `tol` metres: on or past its goal line when the mode has one (`line`, from
/// [`goal_line_heading`]: SOLE stops each grid line there, wherever across), else within `tol`
/// of the point. The rehearsal and the judgement of a run share it.
pub fn at_goal(x: f64, y: f64, goal: Vec2, line: Option<(f64, f64)>, tol: f64) -> bool {
    match line {
        Some(h) => (x - goal.x) * h.0 + (y - goal.y) * h.1 >= -tol,
        None => (x - goal.x).hypot(y - goal.y) <= tol,
    }
}

/// The planner a scenario asks for (or `choice` overrides).
pub fn build_planner(
    s: &Scenario,
    choice: PlannerChoice,
) -> Result<Box<dyn FlowPlanner>, RehearseError> {
    let cfg = flow_config(s);
    // ORCA plans pairs down to exactly the sum of their radii: a margin of eta on each radius
    // keeps the measured separation, not only the planned one, at 2 (eta + mu).
    let margin = s.safety().eta_m;
    let orca = match (choice, s.planner()) {
        (PlannerChoice::Orca, _) => Some(OrcaOptions {
            radius_margin_m: margin,
            ..OrcaOptions::default()
        }),
        (PlannerChoice::Scenario, Planner::Orca(o)) => Some(OrcaOptions {
            time_horizon_s: o.time_horizon_s,
            neighbour_distance_m: o.neighbor_distance_m,
            max_neighbours: o.max_neighbors as usize,
            radius_margin_m: margin,
            ..OrcaOptions::default()
        }),
        _ => None,
    };
    if let Some(options) = orca {
        // ORCA is not given SOLE's obstacles: a plan from it would fly straight through them.
        if matches!(s.mode(), Mode::Sole(_)) {
            return Err(RehearseError::Unsupported("sole with the ORCA planner"));
        }
        return Ok(Box::new(OrcaPlanner::new(cfg, options)));
    }
    let goals = GoalOptions {
        arrival_tolerance_m: s.flight().goal_tolerance_m.min(0.05),
        ..GoalOptions::default()
    };
    Ok(match s.mode() {
        Mode::Sncf(m) => Box::new(SncfPlanner::with_goals(cfg, m.heading_rad, goals)),
        // The layer keeps the team off the intruders; a field rebuilt around them as they move
        // would drag the formation with them (docs/flow.md).
        Mode::Tvnc(_) => {
            Box::new(TvncPlanner::new(cfg, goals).moving_in_field(!s.safety().separation_layer))
        }
        Mode::Tvc(m) => Box::new(TvcPlanner::new(
            cfg,
            TvcOptions {
                delta_m: m.delta_m,
                n_tau: m.n_tau,
                lookahead_dt_s: m.dt_s,
                team_radius_m: m.exclusion_radius_m,
                proximity_m: tvc_proximity_m(s, m),
                // The layer keeps different teams apart; a field rebuilt around their moving
                // agents would drag each formation with the other (docs/flow.md).
                teams_in_field: !s.safety().separation_layer,
                goals,
                ..TvcOptions::default()
            },
        )),
        Mode::Sole(m) => Box::new(sole_planner(s, m, cfg)?),
    })
}

fn sole_point(v: Vec2) -> streamline_flow::sole::Point {
    streamline_flow::sole::Point::new(v.x, v.y)
}

/// Distance at which another team's agent switches `beta` on, whatever the look-ahead boxes
/// say, metres: its exclusion radius, plus the margin an escaping agent must reach, plus one
/// look-ahead (`v n_tau dt`). Closer than that, a disc switched on late can land on top of an
/// agent, which then escapes radially at the speed limit, blind to everyone else (the
/// planner's 0.5 m default is inside `Delta + eta + mu` for the paper's `Delta = 0.4 m`).
pub fn tvc_proximity_m(s: &Scenario, m: &crate::config::Tvc) -> f64 {
    let safety = s.safety();
    m.exclusion_radius_m + safety.eta_m + safety.mu_m + m.speed_mps * m.n_tau as f64 * m.dt_s
}

/// The SOLE planner of a scenario: the arena's horizontal extent, the rows as given, the
/// obstacles inflated by the scenario's `mu + eta`, the flow along +x.
pub fn sole_planner(
    s: &Scenario,
    m: &crate::config::Sole,
    cfg: FlowConfig,
) -> Result<streamline_flow::SolePlanner, streamline_flow::sole::SoleError> {
    use crate::config::Obstacle as O;
    use streamline_flow::sole::{Arena, MeshOptions, Obstacle, Rows, SoleOptions};
    let a = s.arena();
    let arena = Arena::new(a.min_m[0], a.max_m[0], a.min_m[1], a.max_m[1]);
    let obstacles: Vec<Obstacle> = m
        .rows
        .iter()
        .flat_map(|r| r.obstacles.iter())
        .map(|o| match o {
            O::Rectangle {
                center,
                width_m,
                height_m,
            } => Obstacle::Rectangle {
                centre: sole_point(*center),
                half_width_m: width_m / 2.0,
                half_height_m: height_m / 2.0,
            },
            O::Diamond {
                center,
                width_m,
                height_m,
            } => Obstacle::diamond(sole_point(*center), width_m / 2.0, height_m / 2.0),
            O::Circle { center, radius_m } => Obstacle::Circle {
                centre: sole_point(*center),
                radius_m: *radius_m,
            },
            O::Polygon { vertices } => Obstacle::ConvexPolygon {
                vertices: vertices.iter().copied().map(sole_point).collect(),
            },
        })
        .collect();
    let options = SoleOptions {
        agent_radius_m: s.safety().mu_m,
        tracking_error_m: s.safety().eta_m,
        rows: Rows::Explicit {
            ordinates_m: m.rows.iter().map(|r| r.y_m).collect(),
            tolerance_m: 0.05,
        },
        mesh: MeshOptions {
            nodes_phi: m.nodes_along as usize,
            nodes_psi: m.nodes_across as usize,
            ..MeshOptions::default()
        },
        ..SoleOptions::default()
    };
    streamline_flow::SolePlanner::new(&arena, &obstacles, &options, cfg)
}

/// The exclusion radius around singular agents the scenario's mode uses, metres (0 for SOLE).
pub fn exclusion_radius(mode: &Mode) -> f64 {
    match mode {
        Mode::Sncf(m) => m.exclusion_radius_m,
        Mode::Tvnc(m) => m.exclusion_radius_m,
        Mode::Tvc(m) => m.exclusion_radius_m,
        Mode::Sole(_) => 0.0,
    }
}

fn p3(v: Vec2, z: f64) -> Point3 {
    Point3::new(v.x, v.y, z)
}

fn dist_xy(a: Point3, b: Point3) -> f64 {
    (a.x - b.x).hypot(a.y - b.y)
}

/// Horizontal distance from `p` to the nearest side of `fence`, metres (negative outside).
fn fence_margin(fence: &Box3, p: Point3) -> f64 {
    (p.x - fence.min_m[0])
        .min(fence.max_m[0] - p.x)
        .min(p.y - fence.min_m[1])
        .min(fence.max_m[1] - p.y)
}

/// The closest pair `(distance, i, j)`, `i < j`, of the agents `live` (indices into `pos`) for
/// which `pair` holds and whose horizontal distance is below `below`, ties going to the first
/// `(i, j)` in index order (as a loop over every pair in order would find). Sweeps along x,
/// pruning pairs farther apart in x than the best found: near-linear for spread-out agents.
fn closest_below(
    pos: &[Point3],
    live: &[usize],
    below: f64,
    pair: &dyn Fn(usize, usize) -> bool,
) -> Option<(f64, usize, usize)> {
    let mut order = live.to_vec();
    order.sort_by(|&a, &b| pos[a].x.total_cmp(&pos[b].x).then(a.cmp(&b)));
    let mut best: Option<(f64, usize, usize)> = None;
    for (k, &a) in order.iter().enumerate() {
        for &b in &order[k + 1..] {
            let dx = pos[b].x - pos[a].x;
            // dx is a lower bound of the distance; an equal distance may still win a tie.
            if dx >= below || best.is_some_and(|t| dx > t.0) {
                break;
            }
            if !pair(a, b) {
                continue;
            }
            let d = dist_xy(pos[a], pos[b]);
            if d >= below {
                continue;
            }
            let (i, j) = (a.min(b), a.max(b));
            if best.is_none_or(|t| d < t.0 || (d == t.0 && (i, j) < (t.1, t.2))) {
                best = Some((d, i, j));
            }
        }
    }
    best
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

/// Fly `s` on paper: ticks of `dt`, perfect tracking, until every goal is reached or the
/// scenario's duration ends.
pub fn rehearse(
    s: &Scenario,
    choice: PlannerChoice,
    dt: Duration,
) -> Result<Rehearsal, RehearseError> {
    let mut planner = build_planner(s, choice)?;
    let planner_name = planner_name(s, choice);
    let z = s.flight().altitude_m;
    let radius = exclusion_radius(s.mode());
    let agents = s.agents();
    let mut pos: Vec<Point3> = agents.iter().map(|a| p3(a.start, z)).collect();
    // Where each failed agent stopped: it stays singular there (SNCF, Algorithm 2).
    let mut failed_at: Vec<Option<Point3>> = vec![None; agents.len()];
    // Time each agent last entered its goal's tolerance disc (cleared when it leaves).
    let mut arrived: Vec<Option<f64>> = vec![None; agents.len()];
    // SOLE agents whose grid line the station ended at the goal line.
    let mut stopped: Vec<bool> = vec![false; agents.len()];
    // Last phase the planner gave each agent.
    let mut phase: Vec<Option<Phase>> = vec![None; agents.len()];
    // What the planner (or the path) asks of each agent, and the reference that flies it, as
    // in the flight loop: `pos` holds the reference.
    let mut planned: Vec<Option<(Point3, Point3)>> = vec![None; agents.len()];
    let mut shapers: Vec<Shaper> = pos
        .iter()
        .map(|p| {
            let mut sh = Shaper::new(shaping_options(s));
            sh.reset(*p, Point3::new(0.0, 0.0, 0.0));
            sh
        })
        .collect();
    let tol = s.flight().goal_tolerance_m;
    let line_heading = goal_line_heading(s);
    let fence = s.geofence();
    let mut out = Rehearsal {
        planner: planner_name,
        ticks: 0,
        duration_s: 0.0,
        cooperative: None,
        cross_team: None,
        to_singular: None,
        replans: Vec::new(),
        certificates_required: planner_name == "flow"
            && matches!(s.mode(), Mode::Sncf(_))
            && !s.safety().separation_layer,
        goals: Vec::new(),
        goal_outcomes: Vec::new(),
        fence: None,
        newton_max: 0,
        warnings: BTreeMap::new(),
        required_m: s.safety().separation_bound_m(),
        sole: None,
        layer: None,
    };
    let mut separation = Separation::new(s)?;
    let mut plan = Plan::new(planner.mode());
    let steps = (s.duration_s() / dt.as_secs_f64()).ceil() as u64;
    let mut team_agents: Vec<Vec<TeamAgent>> = vec![Vec::new(); s.teams().len()];
    for k in 0..=steps {
        let t_s = k as f64 * dt.as_secs_f64();
        let now = Timestamp::from_secs_f64(t_s);
        for e in &s.timeline().events {
            if e.t_s <= t_s && failed_at[e.agent].is_none() {
                failed_at[e.agent] = Some(pos[e.agent]);
            }
        }
        for p in &s.timeline().paths {
            let v = p.velocity_at(t_s);
            planned[p.agent] = Some((p3(p.position_at(t_s), z), Point3::new(v.x, v.y, 0.0)));
        }
        let mut singular: Vec<SingularAgent> = Vec::new();
        for (i, a) in agents.iter().enumerate() {
            let noncoop = a.role == Role::Noncooperative;
            if let Some(at) = failed_at[i].filter(|_| !noncoop) {
                singular.push(SingularAgent {
                    id: AgentId(i as u32),
                    position: at,
                    radius,
                    velocity: Point3::new(0.0, 0.0, 0.0),
                });
            } else if noncoop {
                let velocity = shapers[i]
                    .reference()
                    .map(|r| r.velocity)
                    .or(planned[i].map(|p| p.1))
                    .unwrap_or_default();
                singular.push(SingularAgent {
                    id: AgentId(i as u32),
                    position: pos[i],
                    radius,
                    velocity,
                });
            }
        }
        for (ti, team) in s.teams().iter().enumerate() {
            team_agents[ti].clear();
            if team.role != Role::Cooperative {
                continue;
            }
            for &i in &team.members {
                if failed_at[i].is_some() || stopped[i] {
                    continue;
                }
                let goal = agents[i].goal.map_or(pos[i], |g| p3(g, z));
                team_agents[ti].push(TeamAgent {
                    id: AgentId(i as u32),
                    position: pos[i],
                    goal,
                });
            }
        }
        let teams: Vec<TeamInput<'_>> = team_agents
            .iter()
            .enumerate()
            .filter(|(ti, _)| s.teams()[*ti].role == Role::Cooperative)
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
        planner
            .tick(&input, &mut plan)
            .map_err(|error| RehearseError::Planner { t_s, error })?;
        out.ticks += 1;
        out.duration_s = t_s;
        for sp in &plan.setpoints {
            let i = sp.id.0 as usize;
            planned[i] = Some((sp.position, sp.velocity));
            phase[i] = Some(sp.phase);
            let Some(g) = agents[i].goal else { continue };
            if let Some(h) = line_heading {
                // The grid line ends on the goal line; the agent hovers there.
                if past_goal_line(sp.position, g, h) {
                    stopped[i] = true;
                    planned[i] = Some((sp.position, Point3::new(0.0, 0.0, 0.0)));
                }
            }
        }
        // Every agent still flying follows its reference (the flight loop's filter), and the
        // separation layer keeps the references apart (as in the flight loop).
        let dt_s = if k == 0 { 0.0 } else { dt.as_secs_f64() };
        if let Some(sep) = separation.as_mut() {
            sep.begin();
        }
        for (i, sh) in shapers.iter_mut().enumerate() {
            let coop = agents[i].role == Role::Cooperative;
            if failed_at[i].is_some() && coop {
                if let (Some(sep), Some(at)) = (separation.as_mut(), failed_at[i]) {
                    sep.uncontrolled(i, at, Point3::new(0.0, 0.0, 0.0));
                }
                continue;
            }
            if let Some((p, v)) = planned[i] {
                let before = sh.reference();
                let r = sh.step(p, v, dt_s);
                pos[i] = r.position;
                match (separation.as_mut(), before) {
                    (Some(sep), Some(b)) if coop => sep.cooperative(i, b, r.velocity),
                    (Some(sep), _) if !coop => sep.uncontrolled(i, r.position, r.velocity),
                    _ => {}
                }
            }
        }
        if let Some(sep) = separation.as_mut() {
            sep.apply(
                dt_s,
                |i, r| {
                    pos[i] = r.position;
                    shapers[i].reset(r.position, r.velocity);
                },
                |_| {},
            )?;
        }
        for i in 0..agents.len() {
            if failed_at[i].is_some() && agents[i].role == Role::Cooperative {
                continue;
            }
            if let Some(g) = agents[i].goal {
                if at_goal(pos[i].x, pos[i].y, g, line_heading, tol) {
                    arrived[i].get_or_insert(t_s);
                } else {
                    arrived[i] = None;
                }
            }
        }
        for d in &plan.diagnostics.teams {
            out.newton_max = out.newton_max.max(d.newton_iterations_max);
            if let (true, Some(c)) = (d.replanned, &d.certificate) {
                out.replans.push(Replan {
                    t_s,
                    team: s.teams()[d.team.0 as usize].name.clone(),
                    certificate: c.clone(),
                });
            }
        }
        if out.sole.is_none() {
            out.sole = plan.diagnostics.sole.clone();
        }
        for w in &plan.diagnostics.warnings {
            *out.warnings.entry(warning_kind(w)).or_default() += 1;
        }
        // Separations the plan makes, between healthy agents of one team, and to singular
        // agents' exclusion circles.
        let live: Vec<usize> = (0..agents.len())
            .filter(|&i| agents[i].role == Role::Cooperative && failed_at[i].is_none())
            .collect();
        for &i in &live {
            let m = fence_margin(fence, pos[i]);
            if out.fence.as_ref().is_none_or(|f| m < f.margin_m) {
                out.fence = Some(FenceMargin {
                    margin_m: m,
                    t_s,
                    agent: agents[i].id.clone(),
                });
            }
            for sg in &singular {
                let d = dist_xy(pos[i], sg.position) - sg.radius;
                let other = &agents[sg.id.0 as usize].id;
                keep_min(&mut out.to_singular, d, t_s, &agents[i].id, other);
            }
        }
        // Pairs: only those closer than the closest so far can matter, so a sweep along x
        // finds them without visiting every pair (n^2 per tick was most of `check`'s time for
        // a large fleet).
        let same_team = |a: usize, b: usize| agents[a].team == agents[b].team;
        for (slot, pair) in [
            (
                &mut out.cooperative,
                &same_team as &dyn Fn(usize, usize) -> bool,
            ),
            (&mut out.cross_team, &|a: usize, b: usize| !same_team(a, b)),
        ] {
            let below = slot.as_ref().map_or(f64::INFINITY, |c| c.distance_m);
            if let Some((d, i, j)) = closest_below(&pos, &live, below, pair) {
                keep_min(slot, d, t_s, &agents[i].id, &agents[j].id);
            }
        }
        // Done when every healthy agent is held: at its streamline's end (SNCF) or arrived
        // by the planner's own account.
        // The reference must have come to rest on the plan's end too (it lags a plan that
        // stops abruptly).
        let settled = |i: usize| {
            planned[i]
                .is_none_or(|(p, _)| dist_xy(pos[i], p) <= 1e-3 && (pos[i].z - p.z).abs() <= 1e-3)
        };
        let all_done = agents.iter().enumerate().all(|(i, a)| {
            a.role != Role::Cooperative
                || failed_at[i].is_some()
                || (stopped[i] && settled(i))
                || (arrived[i].is_some() && phase[i] == Some(Phase::Arrived) && settled(i))
        });
        if all_done {
            break;
        }
    }
    out.goals = agents
        .iter()
        .enumerate()
        .filter(|(i, a)| a.role == Role::Cooperative && failed_at[*i].is_none())
        .map(|(i, a)| (a.id.clone(), arrived[i]))
        .collect();
    out.goal_outcomes = agents
        .iter()
        .enumerate()
        .filter(|(i, a)| a.role == Role::Cooperative && failed_at[*i].is_none())
        .map(|(i, a)| GoalOutcome {
            agent: a.id.clone(),
            reached_s: arrived[i],
            final_miss_m: a.goal.map_or(0.0, |g| dist_xy(pos[i], p3(g, z))),
            final_m: [pos[i].x, pos[i].y],
            blocked_by: a.goal.filter(|_| arrived[i].is_none()).and_then(|g| {
                failed_at.iter().enumerate().find_map(|(k, f)| {
                    f.filter(|p| dist_xy(*p, p3(g, z)) < radius)
                        .map(|_| agents[k].id.clone())
                })
            }),
        })
        .collect();
    out.layer = separation.as_ref().map(Separation::summary);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fence() -> Box3 {
        Box3 {
            min_m: [-2.0, -1.0, 0.0],
            max_m: [2.0, 1.0, 2.0],
        }
    }

    #[test]
    fn fence_margin_is_signed_distance_to_the_nearest_side() {
        let f = fence();
        assert!((fence_margin(&f, Point3::new(0.0, 0.0, 1.0)) - 1.0).abs() < 1e-12);
        assert!((fence_margin(&f, Point3::new(1.9, 0.0, 1.0)) - 0.1).abs() < 1e-12);
        assert!((fence_margin(&f, Point3::new(0.0, -1.25, 1.0)) + 0.25).abs() < 1e-12);
        assert!((fence_margin(&f, Point3::new(-2.5, 0.0, 1.0)) + 0.5).abs() < 1e-12);
    }

    fn clean() -> Rehearsal {
        let closest = |d: f64| {
            Some(Closest {
                distance_m: d,
                t_s: 1.0,
                a: "cf1".into(),
                b: "cf2".into(),
            })
        };
        Rehearsal {
            planner: "flow",
            ticks: 1,
            duration_s: 0.0,
            cooperative: closest(0.5),
            cross_team: closest(0.5),
            to_singular: closest(0.1),
            replans: Vec::new(),
            certificates_required: true,
            goals: vec![("cf1".into(), Some(3.0))],
            goal_outcomes: vec![GoalOutcome {
                agent: "cf1".into(),
                reached_s: Some(3.0),
                final_miss_m: 0.0,
                final_m: [1.0, 0.0],
                blocked_by: None,
            }],
            fence: Some(FenceMargin {
                margin_m: 0.1,
                t_s: 0.0,
                agent: "cf1".into(),
            }),
            newton_max: 1,
            warnings: BTreeMap::new(),
            required_m: 0.24,
            sole: None,
            layer: None,
        }
    }

    /// Every pair in index order, keeping the first strictly closer one: what the sweep
    /// replaces.
    fn brute(
        pos: &[Point3],
        live: &[usize],
        below: f64,
        pair: &dyn Fn(usize, usize) -> bool,
    ) -> Option<(f64, usize, usize)> {
        let mut best: Option<(f64, usize, usize)> = None;
        for (x, &i) in live.iter().enumerate() {
            for &j in &live[x + 1..] {
                let d = dist_xy(pos[i], pos[j]);
                if pair(i, j) && d < best.map_or(below, |b| b.0) {
                    best = Some((d, i, j));
                }
            }
        }
        best
    }

    #[test]
    fn the_sweep_finds_the_pair_a_loop_over_every_pair_finds() {
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for case in 0..200 {
            let n = 2 + case % 40;
            // Half the cases on a grid, where many pairs tie exactly.
            let pos: Vec<Point3> = (0..n)
                .map(|k| {
                    if case % 2 == 0 {
                        Point3::new((k % 5) as f64 * 0.5, (k / 5) as f64 * 0.5, 1.0)
                    } else {
                        Point3::new(next() * 4.0, next() * 4.0, 1.0)
                    }
                })
                .collect();
            let live: Vec<usize> = (0..n).filter(|k| k % 7 != 3).collect();
            let team = |a: usize| a % 3;
            let same = |a: usize, b: usize| team(a) == team(b);
            let other = |a: usize, b: usize| team(a) != team(b);
            for below in [f64::INFINITY, 0.6, 0.5, 0.1] {
                for pair in [&same as &dyn Fn(usize, usize) -> bool, &other] {
                    assert_eq!(
                        closest_below(&pos, &live, below, pair),
                        brute(&pos, &live, below, pair),
                        "case {case}, below {below}"
                    );
                }
            }
        }
    }

    #[test]
    fn every_finding_can_ground_a_scenario() {
        assert!(clean().may_fly());
        let mut r = clean();
        r.fence.as_mut().unwrap().margin_m = -0.01;
        assert!(!r.may_fly(), "outside the geofence");
        let mut r = clean();
        r.cross_team.as_mut().unwrap().distance_m = 0.2;
        assert!(!r.may_fly(), "two teams too close");
        let mut r = clean();
        r.cooperative.as_mut().unwrap().distance_m = 0.2;
        assert!(!r.may_fly(), "teammates too close");
        let mut r = clean();
        r.to_singular.as_mut().unwrap().distance_m = -0.01;
        assert!(!r.may_fly(), "inside an exclusion circle");
        let mut r = clean();
        r.goals[0].1 = None;
        r.goal_outcomes[0].reached_s = None;
        assert!(!r.may_fly(), "goal missed");
        // A goal a failure put inside its zone is left on the margin, not a reason to ground.
        r.goal_outcomes[0].blocked_by = Some("cf2".into());
        assert!(r.may_fly(), "goal blocked by a failure");
    }
}
