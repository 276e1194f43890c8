//! The time-varying modes: TVNC (Algorithm 3) and TVC (Algorithm 4).
//!
//! Both rebuild every team's field every tick: the bulk direction follows the goals
//! (`theta = arg sum_i (z_goal,i - z_i)`, Eq. `thetasecond`) and the singular agents move. The
//! formation is re-mapped into each new field, so Theorem 1 only describes the instant of the
//! tick (notes §2.8); a run-time separation monitor reports any planned pair closer than
//! `2 (eta + mu)`.
//!
//! A uniform flow moves the whole team in parallel, which reaches the goals only when they are
//! a translation of the start formation (notes §2.7). So an agent within `approach_radius` of
//! its goal whose straight line to it is clear (of every disc by the escape margin and of every
//! teammate by `approach_clearance`) leaves the flow and flies straight there. Approaching and
//! arrived agents become small exclusion discs (`arrived_radius`) in their own team's field, so
//! the rest of the team flows around them.
//!
//! TVC adds the look-ahead boxes: agent `i` of team `l` owns a rectangle starting at its planned
//! position, `v n_tau dt` long along its direction of motion (the team's `theta` when it is
//! still) and `2 delta` wide. Condition `zeta` holds when some agent not in `l` lies in some
//! box. With [`BetaRule::Global`] (the paper's rule) `zeta` switches the foreign agents on in
//! every team's field (`beta_l = 1` for all `l`); [`BetaRule::PerTeam`] switches them on only
//! for the teams whose own boxes are hit.

use crate::field::{C64, Disc, Field, Mag, segment_point_distance};
use crate::geom::closest_pair;
use crate::planner::{
    AgentId, Mode, Phase, Plan, PlanError, PlanInput, Planner, SingularAgent, Warning, validate,
};
use crate::sncf::{report_merges, step_dt};
use crate::team::{AgentState, FlowConfig, TeamFlow};
use streamline_core::Timestamp;

/// Goal handling of the time-varying modes (and of SNCF's final approach, which uses
/// `approach_clearance_m` and `arrival_tolerance_m`: see [`crate::sncf`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoalOptions {
    /// Distance to the goal below which an agent may leave the flow, metres.
    pub approach_radius_m: f64,
    /// Clearance from teammates the straight approach line needs, metres.
    pub approach_clearance_m: f64,
    /// Distance at which an approaching agent counts as arrived, metres.
    pub arrival_tolerance_m: f64,
    /// Exclusion radius of approaching and arrived agents in their own team's field, metres.
    pub arrived_radius_m: f64,
    /// Fastest turn of the bulk direction `theta`, radians per second. Eq. `thetasecond`
    /// flips by up to `pi` in one tick when the goals pull in opposite directions (the sum
    /// nearly cancels); the limit turns that chatter into a steady heading.
    pub max_turn_rate_rad_s: f64,
}

impl Default for GoalOptions {
    /// Approach within 1 m, 0.3 m clearance, arrived within 1 cm, 0.2 m arrived discs, turns
    /// at most 1 rad/s.
    fn default() -> Self {
        GoalOptions {
            approach_radius_m: 1.0,
            approach_clearance_m: 0.3,
            arrival_tolerance_m: 0.01,
            arrived_radius_m: 0.2,
            max_turn_rate_rad_s: 1.0,
        }
    }
}

/// A singular agent slower than this counts as still (metres per second): the field wraps it.
pub const MOVING_MPS: f64 = 0.01;

/// The TVNC planner: one cooperative team around non-cooperative agents on their own paths.
#[derive(Debug, Clone)]
pub struct TvncPlanner {
    cfg: FlowConfig,
    goals: GoalOptions,
    moving_in_field: bool,
    team: Option<TeamFlow>,
    last: Option<Timestamp>,
}

impl TvncPlanner {
    /// A TVNC planner; every singular agent is in the field (the paper's rule).
    pub fn new(cfg: FlowConfig, goals: GoalOptions) -> Self {
        TvncPlanner {
            cfg,
            goals,
            moving_in_field: true,
            team: None,
            last: None,
        }
    }

    /// Whether singular agents moving faster than [`MOVING_MPS`] are in the field. `false`
    /// leaves them out (the straight final approach still keeps clear of them): a field
    /// rebuilt every tick around a moving disc drags the formation with it, so the station
    /// leaves intruders to its separation layer when that is on (`docs/flow.md`).
    pub fn moving_in_field(mut self, yes: bool) -> Self {
        self.moving_in_field = yes;
        self
    }

    /// The field of the last tick.
    pub fn field(&self) -> Option<&Field> {
        self.team.as_ref().and_then(|t| t.field.as_ref())
    }
}

fn begin(out: &mut Plan, mode: Mode, now: Timestamp) {
    out.now = now;
    out.setpoints.clear();
    out.diagnostics.mode = mode;
    out.diagnostics.teams.clear();
    out.diagnostics.warnings.clear();
}

impl Planner for TvncPlanner {
    fn mode(&self) -> Mode {
        Mode::Tvnc
    }

    fn tick(&mut self, input: &PlanInput<'_>, out: &mut Plan) -> Result<(), PlanError> {
        validate(input)?;
        let [team_in] = input.teams else {
            return Err(PlanError::TeamCount {
                mode: Mode::Tvnc,
                expected: "1",
                got: input.teams.len(),
            });
        };
        let mut last = self.last;
        let dt = step_dt(&mut last, input.now, self.cfg.max_dt_s)?;
        self.last = last;
        begin(out, Mode::Tvnc, input.now);
        let warnings = &mut out.diagnostics.warnings;
        let team = self.team.get_or_insert_with(|| TeamFlow::new(team_in.id));
        if team.id != team_in.id {
            *team = TeamFlow::new(team_in.id);
        }
        team.sync(team_in.agents, self.cfg.tracking_error_m, warnings);
        let discs: Vec<(AgentId, Disc)> = input.singular.iter().map(singular_disc).collect();
        let wrapped: Vec<(AgentId, Disc)> = input
            .singular
            .iter()
            .filter(|s| self.moving_in_field || s.velocity.xy().mag() <= MOVING_MPS)
            .map(singular_disc)
            .collect();
        step_team(
            team,
            &wrapped,
            &discs,
            true,
            dt,
            &self.cfg,
            &self.goals,
            warnings,
        );
        team.emit(&mut out.setpoints);
        out.diagnostics.teams.push(team.diag.clone());
        monitor(&out.setpoints, input.singular, &self.cfg, warnings);
        Ok(())
    }
}

fn singular_disc(s: &SingularAgent) -> (AgentId, Disc) {
    (
        s.id,
        Disc {
            centre: s.position.xy(),
            radius: s.radius,
        },
    )
}

/// One time-varying tick of one team: goal phases, theta, field, re-map, advance. `foreign`
/// are the discs in the field (already filtered by `beta`); `beta` is for the diagnostics;
/// `avoid` are every non-team agent's discs, whatever `beta`, which a straight approach line
/// must clear.
#[allow(clippy::too_many_arguments)]
fn step_team(
    team: &mut TeamFlow,
    foreign: &[(AgentId, Disc)],
    avoid: &[(AgentId, Disc)],
    beta: bool,
    dt: f64,
    cfg: &FlowConfig,
    goals: &GoalOptions,
    warnings: &mut Vec<Warning>,
) {
    team.diag.replanned = false;
    team.diag.certificate = None;
    // Leave the flow when the way to the goal is clear: near the goal, or when the team's
    // heading takes the agent away from its goal (a single theta cannot bring a scattered
    // team home). An approach whose line stops being clear goes back to the flow.
    let heading = C64::from_polar(1.0, team.diag.theta_rad);
    let snapshot: Vec<(AgentId, C64, Phase, C64)> = team
        .agents
        .iter()
        .map(|a| (a.id, a.z, a.phase, a.goal))
        .collect();
    for a in team.agents.iter_mut() {
        if !matches!(a.phase, Phase::Flow | Phase::Approach) {
            continue;
        }
        let to_goal = a.goal - a.z;
        let near = to_goal.mag() <= goals.approach_radius_m;
        let astray = team.field.is_some() && (to_goal * heading.conj()).re < 0.0;
        if a.phase == Phase::Flow && !(near || astray) {
            continue;
        }
        let clear_of_discs = avoid.iter().all(|(_, d)| {
            segment_point_distance(a.z, a.goal, d.centre) >= d.radius + cfg.escape_margin_m
        });
        // Two agents in the flow whose lines home each pass the other (goals swapped by the
        // way round the singular agents) would wait for each other for ever: the lower id
        // goes first.
        let clear_of_team = snapshot.iter().all(|&(id, z, phase, goal)| {
            id == a.id
                || segment_point_distance(a.z, a.goal, z) >= goals.approach_clearance_m
                || (phase == Phase::Flow
                    && a.id < id
                    && segment_point_distance(z, goal, a.z) < goals.approach_clearance_m)
        });
        a.phase = if clear_of_discs && clear_of_team {
            Phase::Approach
        } else {
            Phase::Flow
        };
    }
    // Bulk direction from the goals of the agents still in the flow (Eq. thetasecond).
    let sum: C64 = team
        .agents
        .iter()
        .filter(|a| matches!(a.phase, Phase::Flow | Phase::Escaping))
        .map(|a| a.goal - a.z)
        .sum();
    let previous = team.diag.theta_rad;
    let theta = if sum.mag() <= 1e-9 {
        previous
    } else if team.field.is_none() {
        // First field of this team: no heading to turn from.
        sum.arg()
    } else {
        let turn = (sum / C64::from_polar(1.0, previous)).arg();
        let cap = goals.max_turn_rate_rad_s.max(0.0) * dt;
        let t = previous + turn.clamp(-cap, cap);
        // Keep theta in (-pi, pi].
        C64::from_polar(1.0, t).arg()
    };
    let mut discs: Vec<(AgentId, Disc)> = foreign.to_vec();
    discs.extend(
        team.agents
            .iter()
            .filter(|a| matches!(a.phase, Phase::Approach | Phase::Arrived))
            .map(|a| {
                (
                    a.id,
                    Disc {
                        centre: a.z,
                        radius: goals.arrived_radius_m,
                    },
                )
            }),
    );
    let plain: Vec<Disc> = discs.iter().map(|(_, d)| *d).collect();
    match Field::build_warm(theta, &plain, &cfg.field, team.field.as_ref()) {
        Ok(field) => {
            report_merges(team.id, &field, &discs, warnings);
            team.remap(field, cfg, Some(cfg.speed_limit_mps * dt), warnings);
        }
        Err(e) => {
            warnings.push(Warning::FieldFailed {
                team: team.id,
                error: e,
            });
            // Without a valid field nobody flows this tick.
            team.field = None;
        }
    }
    team.diag.beta = beta;
    team.diag.theta_rad = theta;
    team.advance_escapes(dt, cfg);
    team.advance_flow(dt, cfg, warnings);
    if team.field.is_none() {
        for a in team.agents.iter_mut() {
            a.velocity = C64::new(0.0, 0.0);
        }
    }
    // Straight final approach.
    for a in team.agents.iter_mut() {
        match a.phase {
            Phase::Approach => {
                let there = approach_step(a, a.goal, dt, cfg, goals);
                if there {
                    a.phase = Phase::Arrived;
                }
            }
            Phase::Arrived => a.velocity = C64::new(0.0, 0.0),
            _ => {}
        }
    }
}

/// One straight step of a final approach to `target` (world frame): at the nominal speed
/// (capped by the speed limit), snapping onto `target` once within `arrival_tolerance` or one
/// step. Returns whether the agent is at `target` (velocity zero); the caller sets the phase.
pub(crate) fn approach_step(
    a: &mut AgentState,
    target: C64,
    dt: f64,
    cfg: &FlowConfig,
    goals: &GoalOptions,
) -> bool {
    let to_goal = target - a.z;
    let dist = to_goal.mag();
    let step = (cfg.speed_mps.min(cfg.speed_limit_mps) * dt).min(dist);
    if dist <= goals.arrival_tolerance_m.max(step) {
        a.z = target;
        a.velocity = C64::new(0.0, 0.0);
        true
    } else {
        let dir = to_goal / dist;
        a.z += dir * step;
        a.velocity = if dt > 0.0 {
            dir * (step / dt)
        } else {
            C64::new(0.0, 0.0)
        };
        false
    }
}

/// Run-time separation monitor (notes §2.8): planned team positions closer than
/// `2 (eta + mu)` to each other, and non-flow agents closer to a singular agent than its
/// exclusion radius.
pub(crate) fn monitor(
    setpoints: &[crate::planner::Setpoint],
    singular: &[SingularAgent],
    cfg: &FlowConfig,
    warnings: &mut Vec<Warning>,
) {
    let required = 2.0 * (cfg.tracking_error_m + cfg.agent_radius_m);
    let pts: Vec<C64> = setpoints.iter().map(|s| s.position.xy()).collect();
    if let Some((d, i, j)) = closest_pair(&pts) {
        if d < required {
            warnings.push(Warning::Separation {
                a: setpoints[i].id,
                b: setpoints[j].id,
                distance: d,
            });
        }
    }
    for s in setpoints.iter().filter(|s| s.phase != Phase::Flow) {
        for h in singular {
            let d = (s.position.xy() - h.position.xy()).mag();
            if d < h.radius {
                warnings.push(Warning::Separation {
                    a: s.id,
                    b: h.id,
                    distance: d,
                });
            }
        }
    }
}

/// When `zeta` switches a team's `beta` on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BetaRule {
    /// The paper's rule: any box hit anywhere sets `beta = 1` for every team.
    #[default]
    Global,
    /// Only a team whose own boxes are hit sets its `beta = 1`.
    PerTeam,
}

/// TVC settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TvcOptions {
    /// Box half-width `delta`, metres (the paper: 0.15 m).
    pub delta_m: f64,
    /// Look-ahead steps `n_tau` (the paper: 3).
    pub n_tau: u32,
    /// The `dt` in the box length `v n_tau dt`, seconds. The paper does not give its planning
    /// step; 0.5 s makes the paper's box 0.45 m long at 0.3 m/s.
    pub lookahead_dt_s: f64,
    /// Exclusion radius `Delta` of another team's agent, metres.
    pub team_radius_m: f64,
    /// A foreign agent this close to a team agent (any direction) also counts as condition
    /// `zeta`, metres. The paper's boxes only look ahead, so two teams passing side by side
    /// would switch `beta` off mid-pass and fly on at whatever lateral gap the detour left;
    /// `0` restores the paper's rule exactly.
    pub proximity_m: f64,
    /// `beta` stays on this long after `zeta` last held, seconds (`0`: the paper's rule).
    pub beta_hold_s: f64,
    /// How `zeta` sets `beta`.
    pub beta_rule: BetaRule,
    /// Whether `beta` puts the other teams' agents into a team's field (the paper's rule).
    /// `false` leaves them out of every field (failed agents stay in): a field rebuilt every
    /// tick around moving discs drags the formation along with them, so the station leaves
    /// different teams to its separation layer when that is on (`docs/flow.md`, "TVC: other
    /// teams"). The straight final approach still keeps clear of them either way.
    pub teams_in_field: bool,
    /// Goal handling.
    pub goals: GoalOptions,
}

impl Default for TvcOptions {
    /// The paper's `delta = 0.15 m`, `n_tau = 3`; `lookahead_dt = 0.5 s`, `Delta = 0.25 m`
    /// (0.6 m spaced agents keep a 0.1 m gap, so a team is not merged into one disc),
    /// proximity 0.5 m, 1 s hold, global rule, other teams in the field, default goal
    /// options.
    fn default() -> Self {
        TvcOptions {
            delta_m: 0.15,
            n_tau: 3,
            lookahead_dt_s: 0.5,
            team_radius_m: 0.25,
            proximity_m: 0.5,
            beta_hold_s: 1.0,
            beta_rule: BetaRule::Global,
            teams_in_field: true,
            goals: GoalOptions::default(),
        }
    }
}

/// The TVC planner: several cooperative teams, each singular to the others when close.
#[derive(Debug, Clone)]
pub struct TvcPlanner {
    cfg: FlowConfig,
    opts: TvcOptions,
    teams: Vec<TeamFlow>,
    /// Per team: last tick `zeta` held for it.
    hold: Vec<(crate::planner::TeamId, Timestamp)>,
    last: Option<Timestamp>,
}

impl TvcPlanner {
    /// A TVC planner.
    pub fn new(cfg: FlowConfig, opts: TvcOptions) -> Self {
        TvcPlanner {
            cfg,
            opts,
            teams: Vec::new(),
            hold: Vec::new(),
            last: None,
        }
    }
}

/// Whether `p` lies in the look-ahead box of an agent at `z` heading along unit `dir`.
pub fn in_box(z: C64, dir: C64, length: f64, delta: f64, p: C64) -> bool {
    let rel = (p - z) * dir.conj();
    rel.re >= 0.0 && rel.re <= length && rel.im.abs() <= delta
}

impl Planner for TvcPlanner {
    fn mode(&self) -> Mode {
        Mode::Tvc
    }

    fn tick(&mut self, input: &PlanInput<'_>, out: &mut Plan) -> Result<(), PlanError> {
        validate(input)?;
        if input.teams.is_empty() {
            return Err(PlanError::TeamCount {
                mode: Mode::Tvc,
                expected: "at least 1",
                got: 0,
            });
        }
        let mut last = self.last;
        let dt = step_dt(&mut last, input.now, self.cfg.max_dt_s)?;
        self.last = last;
        begin(out, Mode::Tvc, input.now);
        let warnings = &mut out.diagnostics.warnings;
        // Teams in input order, keeping the state of those seen before.
        let mut teams = Vec::with_capacity(input.teams.len());
        for t in input.teams {
            let mut flow = match self.teams.iter().position(|x| x.id == t.id) {
                Some(k) => self.teams.swap_remove(k),
                None => TeamFlow::new(t.id),
            };
            flow.sync(t.agents, self.cfg.tracking_error_m, warnings);
            teams.push(flow);
        }
        self.teams = teams;

        // Condition zeta, per team: a foreign agent in one of the team's boxes.
        let length = self.cfg.speed_mps * self.opts.n_tau as f64 * self.opts.lookahead_dt_s;
        let mut hit = vec![false; self.teams.len()];
        for (l, team) in self.teams.iter().enumerate() {
            let heading = C64::from_polar(1.0, team.diag.theta_rad);
            'agents: for a in &team.agents {
                let dir = if a.velocity.mag() > 1e-9 {
                    a.velocity / a.velocity.mag()
                } else {
                    heading
                };
                let foreign_team = self
                    .teams
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| *k != l)
                    .flat_map(|(_, t)| t.agents.iter().map(|b| b.z));
                let singular = input.singular.iter().map(|s| s.position.xy());
                for p in foreign_team.chain(singular) {
                    if in_box(a.z, dir, length, self.opts.delta_m, p)
                        || (p - a.z).mag() < self.opts.proximity_m
                    {
                        hit[l] = true;
                        break 'agents;
                    }
                }
            }
        }
        // Hold beta on for `beta_hold_s` after the last hit, so it does not flicker.
        for (l, h) in hit.iter_mut().enumerate() {
            let id = self.teams[l].id;
            let slot = self.hold.iter().position(|(t, _)| *t == id);
            if *h {
                match slot {
                    Some(k) => self.hold[k].1 = input.now,
                    None => self.hold.push((id, input.now)),
                }
            } else if let Some(k) = slot {
                *h = (input.now - self.hold[k].1).as_secs_f64() < self.opts.beta_hold_s;
            }
        }
        let any = hit.iter().any(|&h| h);
        // Snapshot every team's planned positions so the order teams are stepped in does not
        // change what the others see.
        let snapshot: Vec<Vec<(AgentId, C64)>> = self
            .teams
            .iter()
            .map(|t| t.agents.iter().map(|b| (b.id, b.z)).collect())
            .collect();
        for (l, &team_hit) in hit.iter().enumerate() {
            let beta = self.opts.teams_in_field
                && match self.opts.beta_rule {
                    BetaRule::Global => any,
                    BetaRule::PerTeam => team_hit,
                };
            // Out of the field, another team's agents are healthy agents, not zones: a straight
            // approach keeps from them what it keeps from teammates, so a goal beside another
            // team's parked agent stays reachable.
            let radius = if self.opts.teams_in_field {
                self.opts.team_radius_m
            } else {
                (self.opts.goals.approach_clearance_m - self.cfg.escape_margin_m).max(0.0)
            };
            let mut avoid: Vec<(AgentId, Disc)> = Vec::new();
            for (k, t) in snapshot.iter().enumerate() {
                if k != l {
                    avoid.extend(t.iter().map(|&(id, centre)| (id, Disc { centre, radius })));
                }
            }
            let singular: Vec<(AgentId, Disc)> = input.singular.iter().map(singular_disc).collect();
            // Reported singular agents (failed, non-cooperative) are always avoided; beta only
            // switches the other teams on and off.
            let mut foreign = if beta { avoid.clone() } else { Vec::new() };
            foreign.extend(singular.iter().copied());
            avoid.extend(singular);
            step_team(
                &mut self.teams[l],
                &foreign,
                &avoid,
                beta,
                dt,
                &self.cfg,
                &self.opts.goals,
                warnings,
            );
        }
        for t in &self.teams {
            t.emit(&mut out.setpoints);
            out.diagnostics.teams.push(t.diag.clone());
        }
        monitor(&out.setpoints, input.singular, &self.cfg, warnings);
        Ok(())
    }
}
