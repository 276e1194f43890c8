//! SNCF: stationary non-concurrent failures (Algorithm 2).
//!
//! One healthy team flies a constant bulk direction `theta`. The station reports failed agents
//! as singular agents; the planner latches each one at the position it had when it was first
//! reported (a failed agent is assumed to stay inside its cylinder, Assumption 2) and rebuilds
//! the field only when the failed set changes. In between, the field is fixed, the formation is
//! rigid in the `(phi, psi)` plane, and the certificate of the last replan holds.
//!
//! **Final approach.** Algorithm 2 has no goal term: a streamline ends wherever the field
//! takes it. So an agent leaves the flow and flies straight to the goal it was given once it
//! is *clear of every failed agent*: for each latched disc `h` (centre `c_h`, radius
//! `Delta_h`, along-track coordinate `s_h(p) = (p - c_h) . e^{j theta}`) either
//! - it has passed the disc, `s_h(z) >= Delta_h` (downstream of the disc's rear), or
//! - its goal lies short of the disc, `s_h(goal) <= -(Delta_h + m)` with `m` the tracking
//!   error `eta` (a centre planned `Delta_h + eta` away is measured outside the zone; the
//!   agent's radius is not part of a zone that bounds centres, and the separation layer keeps
//!   the same `Delta_h + eta`),
//! - or it has crossed its goal line (through the goal, across `theta`), from where the flow
//!   would only take it farther away,
//!
//! and in every case the straight segment from its planned position to the goal stays
//! `Delta_h + m` from every centre (or, for an agent whose streamline runs within that
//! margin, no closer than the agent already is). The approach must also keep clear of each teammate: flown
//! straight at the nominal speed against the teammate extrapolated at its last planned
//! velocity, their closest approach before the goal is at least `approach_clearance` (a
//! moving teammate) or `2 (eta + mu)` (an arrived one, which stays where it is). Agents that are not clear stay in the flow: so every agent that still
//! has to go round a failed agent is wrapped by the field and covered by the certificate of
//! the last replan (removing agents from a rigid formation cannot lower its `r_min,0`), and no
//! approach line enters a zone. An approaching agent whose line passes a teammate too close
//! waits (holds its point) for that tick; of two that block each other the lower id goes
//! first. A new failure sends every approach it blocks (and every arrived agent inside the
//! new zone) back to the flow, where the replan maps it (or makes it escape). A goal within
//! `Delta_h + m` of a failed agent cannot be reached: such an agent flies to the point of that
//! margin circle nearest its goal among those it can see in a straight line (sliding round
//! the circle to the radial projection of the goal) and hovers there, in the approach phase
//! (never reported arrived); one that is clear of the failed agents but blocked by a teammate holds where it
//! is, rather than sliding on, once it has crossed its goal line (through the goal, across
//! `theta`) or come within `approach_clearance` of an arrived teammate. One whose goal has no
//! straight line clear of the zones (a goal behind a failed agent, seen from downstream)
//! holds once it has passed every zone and its goal line, rather than riding on.

use crate::field::{C64, Disc, Field, Mag, segment_point_distance};
use crate::planner::{
    AgentId, Mode, Phase, Plan, PlanError, PlanInput, Planner, TeamId, Warning, validate,
};
use crate::team::{AgentState, FlowConfig, TeamFlow};
use crate::tv::{GoalOptions, approach_step};
use streamline_core::Timestamp;

/// The SNCF planner.
#[derive(Debug, Clone)]
pub struct SncfPlanner {
    cfg: FlowConfig,
    goals: GoalOptions,
    theta: f64,
    team: Option<TeamFlow>,
    /// Failed agents, latched where they failed, sorted by id.
    failed: Vec<(AgentId, Disc)>,
    last: Option<Timestamp>,
    /// Whether the certificate of the last replan passed.
    proven: bool,
}

impl SncfPlanner {
    /// A planner flying bulk direction `theta_rad` (radians, world frame, counter-clockwise
    /// from +x), with the default final approach ([`GoalOptions::default`]).
    pub fn new(cfg: FlowConfig, theta_rad: f64) -> Self {
        SncfPlanner::with_goals(cfg, theta_rad, GoalOptions::default())
    }

    /// A planner flying bulk direction `theta_rad` (radians, world frame, counter-clockwise
    /// from +x) whose final approach uses `goals`: `approach_clearance_m` and
    /// `arrival_tolerance_m` (see the module docs); SNCF's field never changes for an
    /// approaching agent, so `approach_radius_m`, `arrived_radius_m` and
    /// `max_turn_rate_rad_s` are not used.
    pub fn with_goals(cfg: FlowConfig, theta_rad: f64, goals: GoalOptions) -> Self {
        SncfPlanner {
            cfg,
            goals,
            theta: theta_rad,
            team: None,
            failed: Vec::new(),
            last: None,
            proven: false,
        }
    }

    /// The settings.
    pub fn config(&self) -> &FlowConfig {
        &self.cfg
    }

    /// The current field, once built.
    pub fn field(&self) -> Option<&Field> {
        self.team.as_ref().and_then(|t| t.field.as_ref())
    }

    /// The fast evaluation's cells for the current field, once a steady tick has built them.
    pub fn fast_field(&self) -> Option<&crate::farfield::FastField> {
        self.team.as_ref().and_then(|t| t.fast.as_ref())
    }

    /// Failed agents and the discs they were latched at (world frame).
    pub fn failed(&self) -> &[(AgentId, Disc)] {
        &self.failed
    }
}

/// `dt` of this tick, seconds, clamped to `max_dt`; zero on the first tick.
pub(crate) fn step_dt(
    last: &mut Option<Timestamp>,
    now: Timestamp,
    max_dt: f64,
) -> Result<f64, PlanError> {
    let dt = match *last {
        None => 0.0,
        Some(prev) if now < prev => {
            return Err(PlanError::TimeWentBackwards {
                now,
                previous: prev,
            });
        }
        Some(prev) => (now - prev).as_secs_f64().min(max_dt.max(0.0)),
    };
    *last = Some(now);
    Ok(dt)
}

impl Planner for SncfPlanner {
    fn mode(&self) -> Mode {
        Mode::Sncf
    }

    fn tick(&mut self, input: &PlanInput<'_>, out: &mut Plan) -> Result<(), PlanError> {
        validate(input)?;
        let [team_in] = input.teams else {
            return Err(PlanError::TeamCount {
                mode: Mode::Sncf,
                expected: "1",
                got: input.teams.len(),
            });
        };
        let mut last = self.last;
        let dt = step_dt(&mut last, input.now, self.cfg.max_dt_s)?;
        self.last = last;
        out.now = input.now;
        out.setpoints.clear();
        out.diagnostics.mode = Mode::Sncf;
        out.diagnostics.teams.clear();
        out.diagnostics.warnings.clear();
        let warnings = &mut out.diagnostics.warnings;

        let team = self.team.get_or_insert_with(|| TeamFlow::new(team_in.id));
        if team.id != team_in.id {
            *team = TeamFlow::new(team_in.id);
        }
        team.diag.replanned = false;
        team.diag.certificate = None;
        let added = team.sync(team_in.agents, self.cfg.tracking_error_m, warnings);

        // Latch new failures where they are now; forget agents no longer reported as failed.
        let mut failed: Vec<(AgentId, Disc)> = input
            .singular
            .iter()
            .map(|s| {
                // `self.failed` is sorted by id: the first entry with this id, by bisection.
                let at = self.failed.partition_point(|(id, _)| *id < s.id);
                let latched = self.failed.get(at).filter(|(id, _)| *id == s.id);
                let disc = match latched {
                    Some((_, d)) => Disc {
                        radius: s.radius,
                        ..*d
                    },
                    None => Disc {
                        centre: s.position.xy(),
                        radius: s.radius,
                    },
                };
                (s.id, disc)
            })
            .collect();
        failed.sort_by_key(|(id, _)| *id);
        let changed = failed != self.failed || team.field.is_none();
        // Which of this tick's discs were latched before.
        let known: Vec<bool> = failed
            .iter()
            .map(|(id, d)| {
                let at = self.failed.partition_point(|(k, _)| k < id);
                self.failed.get(at) == Some(&(*id, *d))
            })
            .collect();
        self.failed = failed;
        let discs: Vec<Disc> = self.failed.iter().map(|(_, d)| *d).collect();
        let heading = C64::from_polar(1.0, self.theta);
        let margin = self.cfg.tracking_error_m;

        if changed {
            // A new failure: approaches it blocks go back to the flow, and arrived agents
            // inside its zone too; the re-map below places them (or makes them escape).
            for a in team.agents.iter_mut() {
                let back = match a.phase {
                    Phase::Approach => {
                        let new = |h: usize| !known.get(h).copied().unwrap_or(false);
                        approach_target(a, &discs, &new, heading, margin).is_none()
                    }
                    Phase::Arrived => discs
                        .iter()
                        .any(|d| (a.z - d.centre).mag() < d.radius + margin),
                    _ => false,
                };
                if back {
                    a.phase = Phase::Flow;
                    a.velocity = C64::new(0.0, 0.0);
                }
            }
        }
        if changed {
            match Field::build(self.theta, &discs, &self.cfg.field) {
                Ok(field) => {
                    report_merges(team.id, &field, &self.failed, warnings);
                    team.remap(field, &self.cfg, None, warnings);
                }
                Err(e) => warnings.push(Warning::FieldFailed {
                    team: team.id,
                    error: e,
                }),
            }
        } else if added || team.escape_done(&self.cfg) {
            if let Some(field) = team.field.take() {
                team.remap(field, &self.cfg, None, warnings);
            }
        }
        let cfg = &self.cfg;
        let moving = leave_flow(team, &discs, heading, cfg, &self.goals);
        team.advance_escapes(dt, cfg);
        if team.field.is_some() {
            team.advance_flow(dt, cfg, warnings);
        }
        for (a, go) in team.agents.iter_mut().zip(moving) {
            match (a.phase, go) {
                (Phase::Approach, Some(target)) => {
                    let there = approach_step(a, target, dt, cfg, &self.goals);
                    // At a goal moved out of a zone it hovers, still approaching.
                    if there && target == a.goal {
                        a.phase = Phase::Arrived;
                    }
                }
                (Phase::Approach, None) | (Phase::Arrived, _) => a.velocity = C64::new(0.0, 0.0),
                _ => {}
            }
        }
        team.diag.beta = true;
        team.diag.theta_rad = self.theta;
        team.emit(&mut out.setpoints);
        out.diagnostics.teams.push(team.diag.clone());
        // Theorem 1 proves the planned separation while the last certificate passed and every
        // agent is in the formation; otherwise the run-time monitor watches.
        if let Some(c) = &team.diag.certificate {
            self.proven = c.passed;
        }
        if !self.proven || out.setpoints.iter().any(|s| s.phase != Phase::Flow) {
            crate::tv::monitor(
                &out.setpoints,
                input.singular,
                &self.cfg,
                &mut out.diagnostics.warnings,
            );
        }
        Ok(())
    }
}

pub(crate) fn report_merges(
    team: TeamId,
    field: &Field,
    ids: &[(AgentId, Disc)],
    warnings: &mut Vec<Warning>,
) {
    for b in field.bodies().iter().filter(|b| b.members.len() > 1) {
        warnings.push(Warning::Merged {
            team,
            agents: b
                .members
                .iter()
                .filter_map(|&m| ids.get(m).map(|(id, _)| *id))
                .collect(),
            radius: b.radius,
        });
    }
}

/// Where an agent clear of every failed agent flies (its goal, or the nearest point outside
/// every zone by `margin` when the goal is inside one), world frame, metres; `None` while it is
/// not clear (see the module docs). The along-track test (passed the disc, or goal short of
/// it) applies to the discs `banded` selects: all of them for an agent in the flow, the new
/// ones for an approach a failure may block. An approach already under way keeps its line, so
/// only its distance to the centres is checked again (the rest of a straight segment is never
/// closer to a point than the whole).
fn approach_target(
    a: &AgentState,
    discs: &[Disc],
    banded: &dyn Fn(usize) -> bool,
    heading: C64,
    margin: f64,
) -> Option<C64> {
    let target = reachable_goal(a.goal, a.z, discs, margin)?;
    let along = |p: C64, d: &Disc| ((p - d.centre) * heading.conj()).re;
    // Past its goal line: the flow would only take it farther from its goal.
    let past_line = ((a.z - a.goal) * heading.conj()).re >= 0.0;
    discs
        .iter()
        .enumerate()
        .all(|(h, d)| {
            let passed = along(a.z, d) >= d.radius;
            let short = along(target, d) <= -(d.radius + margin);
            // A streamline may run within the margin: from there the line must at least
            // not come closer than the agent already is (less the cut of a step along the
            // margin circle, see `reachable_goal`).
            let need = (d.radius + margin).min((a.z - d.centre).mag()) - 2.0 * ARC_CUT_M;
            (!banded(h) || passed || short || past_line)
                && segment_point_distance(a.z, target, d.centre) >= need
        })
        .then_some(target)
}

/// How far a straight step to a goal moved onto a margin circle may cut inside that circle,
/// metres: an agent on the circle then slides round it at its speed (0.5 mm: about 0.1 rad
/// of a 0.4 m circle per target) instead of creeping.
const ARC_CUT_M: f64 = 5e-4;

/// `goal` moved out of every disc it is within `radius + margin` of (a few rounds, for
/// overlapping discs), metres, world frame; `None` if no such point is found. The point is on
/// that margin circle, as near the goal as the part of the circle seen from `from` (the
/// agent) allows: the straight line to it then stays outside the circle, and as the agent
/// comes round the seen arc widens and the point slides to the radial projection of the goal.
fn reachable_goal(goal: C64, from: C64, discs: &[Disc], margin: f64) -> Option<C64> {
    let mut g = goal;
    for _ in 0..4 {
        let mut moved = false;
        for d in discs {
            let want = d.radius + margin;
            let rel = g - d.centre;
            if rel.mag() >= want {
                continue;
            }
            let seen = from - d.centre;
            let dist = seen.mag();
            let towards = if rel.mag() > 1e-12 {
                rel.arg()
            } else {
                seen.arg()
            };
            // Half-angle of the arc seen from the agent, but at least the arc whose chord
            // cuts `ARC_CUT_M` into the circle: from on the circle the seen arc is empty,
            // and an agent there would only creep round it (the target a hair ahead).
            let seen_half = if dist > want {
                (want / dist).acos() * (1.0 - 1e-6)
            } else {
                0.0
            };
            let half = seen_half.max(2.0 * (1.0 - ARC_CUT_M / want).clamp(-1.0, 1.0).acos());
            let off = C64::from_polar(1.0, towards - seen.arg()).arg();
            let angle = seen.arg() + off.clamp(-half, half);
            // A hair beyond, so the segment test (>=) accepts it after rounding.
            g = d.centre + C64::from_polar(want * (1.0 + 1e-9), angle);
            moved = true;
        }
        if !moved {
            return Some(g);
        }
    }
    None
}

/// Phase changes of one tick: flow agents that are clear of every failed agent (and whose
/// line clears their teammates) start their final approach; an agent past its goal line that
/// is clear of the failed agents but blocked by a teammate holds there. Returns, per agent,
/// the point an approaching agent steps toward this tick (`None`: it waits).
fn leave_flow(
    team: &mut TeamFlow,
    discs: &[Disc],
    heading: C64,
    cfg: &FlowConfig,
    goals: &GoalOptions,
) -> Vec<Option<C64>> {
    let margin = cfg.tracking_error_m;
    let required = 2.0 * (cfg.tracking_error_m + cfg.agent_radius_m);
    let snapshot: Vec<(AgentId, C64, Phase, C64)> = team
        .agents
        .iter()
        .map(|a| (a.id, a.z, a.phase, a.velocity))
        .collect();
    let targets: Vec<Option<C64>> = team
        .agents
        .iter()
        .map(|a| match a.phase {
            Phase::Flow => approach_target(a, discs, &|_| true, heading, margin),
            Phase::Approach => approach_target(a, discs, &|_| false, heading, margin),
            _ => None,
        })
        .collect();
    let speed = cfg.speed_mps.min(cfg.speed_limit_mps).max(1e-9);
    // Whether agent `i`, flying straight to `t` at the approach speed, would pass teammate
    // `j` (extrapolated at its last velocity) too close before it gets there.
    let blocks = |i: usize, t: C64, j: usize| {
        let (_, zi, _, _) = snapshot[i];
        let (_, zj, pj, vj) = snapshot[j];
        let need = if pj == Phase::Arrived {
            required
        } else {
            goals.approach_clearance_m
        };
        let to = t - zi;
        let len = to.mag();
        let vi = if len > 0.0 {
            to * (speed / len)
        } else {
            C64::new(0.0, 0.0)
        };
        closest_approach(zj - zi, vj - vi, len / speed) < need
    };
    let mut out = vec![None; team.agents.len()];
    for (i, a) in team.agents.iter_mut().enumerate() {
        let Some(t) = targets[i] else {
            // No straight line home (its goal is behind a failed agent's zone): once past
            // its goal line and every zone, the flow would only carry it away; it holds.
            let past_all = discs
                .iter()
                .all(|d| ((a.z - d.centre) * heading.conj()).re >= d.radius);
            if a.phase == Phase::Flow && past_all && ((a.z - a.goal) * heading.conj()).re >= 0.0 {
                a.phase = Phase::Approach;
            }
            continue;
        };
        if !matches!(a.phase, Phase::Flow | Phase::Approach) {
            continue;
        }
        let blocked = (0..snapshot.len()).any(|j| {
            if j == i || !blocks(i, t, j) {
                return false;
            }
            // Two approaching agents blocking each other: the lower id goes first.
            let mutual =
                snapshot[j].2 == Phase::Approach && targets[j].is_some_and(|tj| blocks(j, tj, i));
            !(mutual && snapshot[i].0 < snapshot[j].0)
        });
        let past_line = ((a.z - a.goal) * heading.conj()).re >= 0.0;
        // A streamline does not know where teammates hover: one that reaches an arrived
        // teammate ends there.
        let at_arrived = snapshot.iter().any(|(id, z, p, _)| {
            *id != a.id && *p == Phase::Arrived && (a.z - z).mag() < goals.approach_clearance_m
        });
        if !blocked {
            a.phase = Phase::Approach;
            out[i] = Some(t);
        } else if a.phase == Phase::Flow && (past_line || at_arrived) {
            a.phase = Phase::Approach;
        }
    }
    out
}

/// Smallest distance over `0..=horizon` seconds between two points moving apart from the
/// relative position `p` (metres) at the relative velocity `w` (m/s).
fn closest_approach(p: C64, w: C64, horizon: f64) -> f64 {
    let ww = w.norm_sqr();
    let t = if ww > 0.0 {
        (-(p * w.conj()).re / ww).clamp(0.0, horizon.max(0.0))
    } else {
        0.0
    };
    (p + w * t).mag()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Point3;
    use crate::planner::{SingularAgent, TeamAgent, TeamInput, test_agent as agent};

    const DELTA: f64 = 0.4;

    /// Fly `team` for `ticks` of 10 ms; `fail` = (id, tick) leaves the team there and becomes
    /// singular where it was. Returns every plan.
    fn fly(team: &[TeamAgent], fail: Option<(u32, usize)>, ticks: usize) -> Vec<Plan> {
        let mut planner = SncfPlanner::new(FlowConfig::default(), 0.0);
        let mut team = team.to_vec();
        let mut singular: Vec<SingularAgent> = Vec::new();
        let mut plan = Plan::new(Mode::Sncf);
        let mut plans = Vec::new();
        for k in 0..ticks {
            if let Some((id, _)) = fail.filter(|f| f.1 == k) {
                if let Some(i) = team.iter().position(|a| a.id == AgentId(id)) {
                    let a = team.remove(i);
                    singular.push(SingularAgent {
                        id: a.id,
                        position: a.position,
                        radius: DELTA,
                        velocity: Point3::new(0.0, 0.0, 0.0),
                    });
                }
            }
            let teams = [TeamInput {
                id: TeamId(1),
                agents: &team,
            }];
            let input = PlanInput {
                now: Timestamp::from_millis(10 * k as u64),
                teams: &teams,
                singular: &singular,
            };
            planner.tick(&input, &mut plan).unwrap();
            for a in team.iter_mut() {
                if let Some(s) = plan.setpoint(a.id) {
                    a.position = s.position;
                }
            }
            // Every agent stays out of every zone, whatever its phase (none starts inside).
            for s in &plan.setpoints {
                for h in &singular {
                    let d = (s.position.xy() - h.position.xy()).mag();
                    assert!(d >= DELTA - 1e-3, "{:?} {d} m from {}", s.id, h.id);
                }
            }
            plans.push(plan.clone());
        }
        plans
    }

    #[test]
    fn agent_past_a_failed_agent_turns_to_a_goal_off_its_streamline() {
        // Agent 2 flies 0.5 m beside agent 1, which fails at 1 s; its goal is 0.6 m to the
        // side of where its streamline goes. Agent 3, far aside, keeps going straight.
        let team = [
            agent(1, -1.0, 0.0, 3.0, 0.0),
            agent(2, -1.0, 0.5, 2.0, 1.1),
            agent(3, -1.0, 2.0, 2.0, 2.0),
        ];
        let plans = fly(&team, Some((1, 100)), 2000);
        let centre = C64::new(-1.0 + 0.3, 0.0);
        let mut phases = Vec::new();
        for p in &plans[100..] {
            let s = p.setpoint(AgentId(2)).unwrap();
            let x = s.position.x;
            if phases.last() != Some(&s.phase) {
                phases.push(s.phase);
            }
            if s.phase == Phase::Flow {
                // Still going round: it rides the streamline until it has passed the disc,
                // and that streamline goes nowhere near the goal's y = 1.1 m.
                assert!(x < centre.re + DELTA + 0.05, "{x}");
                assert!(s.position.y < 0.9, "{:?}", s.position);
            }
            if s.phase == Phase::Approach {
                assert!(
                    x >= centre.re + DELTA - 1e-9,
                    "left the flow only once past: {x}"
                );
            }
        }
        assert_eq!(
            phases,
            [Phase::Flow, Phase::Approach, Phase::Arrived],
            "flow round the disc, then the approach"
        );
        let last = plans.last().unwrap();
        for (id, gx, gy) in [(2, 2.0, 1.1), (3, 2.0, 2.0)] {
            let s = last.setpoint(AgentId(id)).unwrap();
            assert_eq!(s.phase, Phase::Arrived, "{s:?}");
            assert!((s.position.xy() - C64::new(gx, gy)).mag() < 1e-12, "{s:?}");
            assert_eq!(s.velocity.xy(), C64::new(0.0, 0.0));
        }
        // The replan at the failure certified the agents that had to go round it.
        let cert = plans[100].diagnostics.teams[0]
            .certificate
            .as_ref()
            .unwrap();
        assert!(cert.passed, "{cert}");
    }

    #[test]
    fn agent_still_upstream_keeps_riding_its_streamline() {
        // Agent 2 is 1.5 m behind the failed agent, 0.3 m aside: until it has passed the
        // disc it is in the flow, and every flow step is the field's own (it goes round).
        let team = [agent(1, 0.0, 0.0, 4.0, 0.0), agent(2, -1.5, 0.3, 2.0, 0.3)];
        let plans = fly(&team, Some((1, 1)), 1500);
        let mut closest = f64::INFINITY;
        let mut left_at = None;
        for (k, p) in plans.iter().enumerate().skip(1) {
            let s = p.setpoint(AgentId(2)).unwrap();
            let z = s.position.xy();
            let along = z.re - 0.0;
            match s.phase {
                Phase::Flow => {
                    assert!(left_at.is_none(), "never back in the flow");
                    assert!(along < DELTA + 0.05, "{z}");
                    closest = closest.min(z.mag());
                }
                Phase::Approach | Phase::Arrived => {
                    left_at.get_or_insert(k);
                    assert!(along >= DELTA - 1e-9, "{z}");
                }
                Phase::Escaping => panic!("never inside"),
            }
        }
        assert!(left_at.is_some(), "then it turned to its goal");
        // Going round: its streamline was pushed out of the disc, past 0.3 m.
        assert!((DELTA..0.6).contains(&closest), "{closest}");
        let s = plans.last().unwrap().setpoint(AgentId(2)).unwrap();
        assert_eq!(s.phase, Phase::Arrived);
        assert!((s.position.xy() - C64::new(2.0, 0.3)).mag() < 1e-12);
    }

    #[test]
    fn a_new_failure_sends_a_blocked_approach_back_to_the_flow() {
        // No failure: both approach from the start. Agent 1 then fails 0.8 m ahead of agent
        // 2's line: agent 2 must go round it in the flow, and never enters its zone.
        let team = [
            agent(1, 0.0, 0.0, 4.0, 0.0),
            agent(2, -0.8, 0.05, 3.0, 0.05),
        ];
        let plans = fly(&team, Some((1, 50)), 2000);
        assert_eq!(
            plans[10].setpoint(AgentId(2)).unwrap().phase,
            Phase::Approach
        );
        assert_eq!(
            plans[50].setpoint(AgentId(2)).unwrap().phase,
            Phase::Flow,
            "the failure blocks its line"
        );
        assert!(plans[50].diagnostics.teams[0].replanned);
        let s = plans.last().unwrap().setpoint(AgentId(2)).unwrap();
        assert_eq!(s.phase, Phase::Arrived, "{s:?}");
    }

    #[test]
    fn a_goal_inside_a_zone_is_approached_to_its_edge_and_never_reported_reached() {
        let team = [agent(1, 0.0, 0.0, 4.0, 0.0), agent(2, -1.0, 0.7, 0.3, 0.1)];
        let plans = fly(&team, Some((1, 1)), 1500);
        let s = plans.last().unwrap().setpoint(AgentId(2)).unwrap();
        assert_eq!(s.phase, Phase::Approach, "{s:?}");
        let r = s.position.xy().mag();
        let margin = FlowConfig::default().tracking_error_m;
        assert!((r - (DELTA + margin)).abs() < 1e-6, "{r}");
        assert_eq!(s.velocity.xy(), C64::new(0.0, 0.0));
    }

    #[test]
    fn a_goal_just_outside_a_zone_behind_it_is_reached_round_the_margin_circle() {
        // Agent 2's goal is right behind the failed agent, 1 cm outside its zone, so inside
        // the margin: the target is the margin circle's point nearest the goal, 4 cm from it.
        // An agent that meets the circle elsewhere slides round it at its speed (it used to
        // creep, its target a hair ahead on the circle, about 2 mm/s).
        let team = [
            agent(1, 0.0, 0.0, 4.0, 0.0),
            agent(2, -1.0, 0.5, DELTA + 0.01, 0.0),
        ];
        let plans = fly(&team, Some((1, 1)), 1500);
        let goal = C64::new(DELTA + 0.01, 0.0);
        let margin = FlowConfig::default().tracking_error_m;
        let at = plans
            .iter()
            .position(|p| {
                let s = p.setpoint(AgentId(2)).unwrap();
                (s.position.xy() - goal).mag() <= margin - 0.01 + 1e-6
            })
            .expect("reaches the margin circle's point nearest its goal");
        // 1.5 m round the zone at 0.3 m/s and the slide: well within 15 s.
        assert!(at < 1000, "after {at} ticks");
        let s = plans.last().unwrap().setpoint(AgentId(2)).unwrap();
        assert!(
            (s.position.xy().mag() - (DELTA + margin)).abs() < 1e-6,
            "{s:?}"
        );
    }

    #[test]
    fn an_agent_whose_goal_is_behind_a_zone_holds_instead_of_riding_away() {
        // Agent 2's goal is 0.7 m upstream of agent 1's zone centre. Agent 2 starts beside
        // the failed agent, past its own goal line, and the straight line back passes 0.41 m
        // from the centre (inside the margin `Delta + eta` = 0.45 m): it goes round in the
        // flow, then holds downstream instead of sliding on.
        let team = [agent(1, 0.0, 0.0, 4.0, 0.0), agent(2, 0.0, 0.5, -0.7, 0.0)];
        let plans = fly(&team, Some((1, 1)), 1500);
        let s = plans.last().unwrap().setpoint(AgentId(2)).unwrap();
        assert_eq!(s.phase, Phase::Approach, "{s:?}");
        assert_eq!(s.velocity.xy(), C64::new(0.0, 0.0));
        assert!(
            s.position.x >= DELTA && s.position.x < DELTA + 0.05,
            "held just past the zone: {:?}",
            s.position
        );
    }

    #[test]
    fn closest_approach_of_two_moving_points() {
        // Head-on at 1 m/s each, 2 m apart, 0.1 m offset: they pass at 0.1 m after 1 s.
        let d = closest_approach(C64::new(2.0, 0.1), C64::new(-2.0, 0.0), 5.0);
        assert!((d - 0.1).abs() < 1e-12, "{d}");
        // The horizon ends first.
        let d = closest_approach(C64::new(2.0, 0.1), C64::new(-2.0, 0.0), 0.5);
        assert!((d - C64::new(1.0, 0.1).mag()).abs() < 1e-12, "{d}");
        // Moving apart: now is the closest.
        assert_eq!(
            closest_approach(C64::new(1.0, 0.0), C64::new(1.0, 0.0), 3.0),
            1.0
        );
    }
}
