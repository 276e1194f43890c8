//! A plan-only rehearsal of a scenario: the planner flies the mission on virtual time with
//! perfect tracking (every agent is where it was told to be), scripted failures and
//! non-cooperative paths included. `streamline check` uses it to report, before anything
//! flies, the Theorem 1 certificate at every replan, the closest approaches the plan itself
//! makes, and whether every goal is reached. It proves nothing about tracking: the flight's
//! own monitor does that with measured positions.

use std::collections::BTreeMap;
use std::time::Duration;

use streamline_core::Timestamp;
use streamline_flow::{
    AgentId, Certificate, FlowConfig, GoalOptions, OrcaOptions, OrcaPlanner, Phase, Plan,
    PlanError, PlanInput, Planner as FlowPlanner, Point3, SingularAgent, SncfPlanner, TeamAgent,
    TeamId, TeamInput, TvcOptions, TvcPlanner, TvncPlanner, Warning,
};
use thiserror::Error;

use crate::config::{Mode, Planner, Role, Scenario, Vec2};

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
    /// Closest approach of a cooperative agent to a singular agent's exclusion circle
    /// (negative: inside it).
    pub to_singular: Option<Closest>,
    /// Every certificate issued at a replan.
    pub replans: Vec<Replan>,
    /// Whether the certificates are a requirement: Theorem 1 covers the stationary field of
    /// SNCF; with moving singular agents (TVNC, TVC) no theorem holds between replans (notes
    /// §2.8), so there they are reported and the separations decide.
    pub certificates_required: bool,
    /// Per cooperative agent, mission time its goal was reached, `None` if never.
    pub goals: Vec<(String, Option<f64>)>,
    /// Largest Newton iteration count of any tick.
    pub newton_max: u32,
    /// Warnings by kind, counted over all ticks.
    pub warnings: BTreeMap<&'static str, u64>,
    /// The separation the plan must keep, `2 (eta + mu)`, metres.
    pub required_m: f64,
    /// SOLE: mesh quality and the agents' line clearances, as of the first tick.
    pub sole: Option<streamline_flow::SoleDiagnostics>,
}

impl Rehearsal {
    /// True when the plan keeps every bound, every certificate passes and every goal is met.
    pub fn may_fly(&self) -> bool {
        self.cooperative
            .as_ref()
            .is_none_or(|c| c.distance_m >= self.required_m - 1e-9)
            && self
                .to_singular
                .as_ref()
                .is_none_or(|c| c.distance_m >= 0.0)
            && (!self.certificates_required || self.replans.iter().all(|r| r.certificate.passed))
            && self.goals.iter().all(|(_, t)| t.is_some())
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

/// `orca` or `flow`: the planner `choice` picks for `s`.
pub fn planner_name(s: &Scenario, choice: PlannerChoice) -> &'static str {
    match (choice, s.planner()) {
        (PlannerChoice::Orca, _) | (PlannerChoice::Scenario, Planner::Orca(_)) => "orca",
        _ => "flow",
    }
}

/// The planner a scenario asks for (or `choice` overrides).
pub fn build_planner(
    s: &Scenario,
    choice: PlannerChoice,
) -> Result<Box<dyn FlowPlanner>, RehearseError> {
    let cfg = flow_config(s);
    let orca = match (choice, s.planner()) {
        (PlannerChoice::Orca, _) => Some(OrcaOptions::default()),
        (PlannerChoice::Scenario, Planner::Orca(o)) => Some(OrcaOptions {
            time_horizon_s: o.time_horizon_s,
            neighbour_distance_m: o.neighbor_distance_m,
            max_neighbours: o.max_neighbors as usize,
            ..OrcaOptions::default()
        }),
        _ => None,
    };
    if let Some(options) = orca {
        return Ok(Box::new(OrcaPlanner::new(cfg, options)));
    }
    let goals = GoalOptions {
        arrival_tolerance_m: s.flight().goal_tolerance_m.min(0.05),
        ..GoalOptions::default()
    };
    Ok(match s.mode() {
        Mode::Sncf(m) => Box::new(SncfPlanner::new(cfg, m.heading_rad)),
        Mode::Tvnc(_) => Box::new(TvncPlanner::new(cfg, goals)),
        Mode::Tvc(m) => Box::new(TvcPlanner::new(
            cfg,
            TvcOptions {
                delta_m: m.delta_m,
                n_tau: m.n_tau,
                lookahead_dt_s: m.dt_s,
                team_radius_m: m.exclusion_radius_m,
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
    let mut arrived: Vec<Option<f64>> = vec![None; agents.len()];
    let tol = s.flight().goal_tolerance_m;
    let mut out = Rehearsal {
        planner: planner_name,
        ticks: 0,
        duration_s: 0.0,
        cooperative: None,
        to_singular: None,
        replans: Vec::new(),
        certificates_required: planner_name == "flow" && matches!(s.mode(), Mode::Sncf(_)),
        goals: Vec::new(),
        newton_max: 0,
        warnings: BTreeMap::new(),
        required_m: s.safety().separation_bound_m(),
        sole: None,
    };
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
            pos[p.agent] = p3(p.position_at(t_s), z);
        }
        let mut singular: Vec<SingularAgent> = Vec::new();
        for (i, a) in agents.iter().enumerate() {
            let noncoop = a.role == Role::Noncooperative;
            if let Some(at) = failed_at[i].filter(|_| !noncoop) {
                singular.push(SingularAgent {
                    id: AgentId(i as u32),
                    position: at,
                    radius,
                });
            } else if noncoop {
                singular.push(SingularAgent {
                    id: AgentId(i as u32),
                    position: pos[i],
                    radius,
                });
            }
        }
        for (ti, team) in s.teams().iter().enumerate() {
            team_agents[ti].clear();
            if team.role != Role::Cooperative {
                continue;
            }
            for &i in &team.members {
                if failed_at[i].is_some() || arrived[i].is_some() {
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
            pos[i] = sp.position;
            let reached = agents[i]
                .goal
                .is_some_and(|g| dist_xy(sp.position, p3(g, z)) <= tol);
            if arrived[i].is_none() && (reached || sp.phase == Phase::Arrived) {
                arrived[i] = Some(t_s);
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
        for team in s.teams().iter().filter(|t| t.role == Role::Cooperative) {
            for (x, &i) in team.members.iter().enumerate() {
                if failed_at[i].is_some() {
                    continue;
                }
                for &j in &team.members[x + 1..] {
                    if failed_at[j].is_none() {
                        let d = dist_xy(pos[i], pos[j]);
                        keep_min(&mut out.cooperative, d, t_s, &agents[i].id, &agents[j].id);
                    }
                }
                for sg in &singular {
                    let d = dist_xy(pos[i], sg.position) - sg.radius;
                    let other = &agents[sg.id.0 as usize].id;
                    keep_min(&mut out.to_singular, d, t_s, &agents[i].id, other);
                }
            }
        }
        let all_done = agents.iter().enumerate().all(|(i, a)| {
            a.role != Role::Cooperative || failed_at[i].is_some() || arrived[i].is_some()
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
    Ok(out)
}
