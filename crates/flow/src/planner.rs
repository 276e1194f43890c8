//! The interface every planner implements (SNCF, TVNC, TVC, SOLE and the ORCA baseline), so the
//! station can fly any scenario with any of them.
//!
//! Each tick the caller hands in `now`, the cooperative teams (agents with positions and goals)
//! and the singular agents (positions and exclusion radii); the planner fills a [`Plan`]: one
//! [`Setpoint`] per cooperative agent (desired position and velocity feed-forward, world frame)
//! and [`Diagnostics`]. Planners keep their own state between ticks (the planned `(phi, psi)` of
//! every agent), so they take `&mut self`.
//!
//! Planned positions are carried from tick to tick: the position an agent reports is used when
//! it enters the plan (first tick, or after an escape) and to check tracking; it is not fed back
//! into the flow every tick, because Theorem 1 holds for the *planned* formation, which moves as
//! a rigid body in the `(phi, psi)` plane. Tracking error is the `eta` of the certificate.

use crate::certificate::Certificate;
use crate::field::FieldError;
use crate::geom::Point3;
use crate::newton::NewtonError;
use crate::sole::{SoleDiagnostics, SoleError};
use std::fmt;
use streamline_core::Timestamp;
use thiserror::Error;

/// Identifier of one agent (a Crazyflie); stable over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct AgentId(pub u32);

impl fmt::Display for AgentId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "agent {}", self.0)
    }
}

/// Identifier of one cooperative team.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct TeamId(pub u32);

impl fmt::Display for TeamId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "team {}", self.0)
    }
}

/// A cooperative agent as reported this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeamAgent {
    /// Which agent.
    pub id: AgentId,
    /// Measured position, metres, world frame (z up).
    pub position: Point3,
    /// Goal position, metres, world frame (z up); SNCF flies to it once the agent is clear
    /// of every failed agent (its final approach), SOLE ignores it.
    pub goal: Point3,
}

/// A team agent at `(x, y)` with its goal at `(gx, gy)`, both at 1 m altitude (metres, world
/// frame): the unit tests' shorthand.
#[cfg(test)]
pub(crate) fn test_agent(id: u32, x: f64, y: f64, gx: f64, gy: f64) -> TeamAgent {
    TeamAgent {
        id: AgentId(id),
        position: Point3::new(x, y, 1.0),
        goal: Point3::new(gx, gy, 1.0),
    }
}

/// A singular (failed, non-cooperative or foreign) agent the flow must wrap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SingularAgent {
    /// Which agent.
    pub id: AgentId,
    /// Measured position, metres, world frame; only x, y matter.
    pub position: Point3,
    /// Exclusion radius `Delta_h`, metres.
    pub radius: f64,
    /// Velocity, m/s, world frame; only x, y matter. Zero for a failed agent (latched where it
    /// failed); a non-cooperative agent's along its path. The time-varying modes can leave
    /// moving singular agents out of the field (see [`crate::tv`]).
    pub velocity: Point3,
}

/// One cooperative team this tick.
#[derive(Debug, Clone, Copy)]
pub struct TeamInput<'a> {
    /// Which team.
    pub id: TeamId,
    /// Its healthy, cooperative agents.
    pub agents: &'a [TeamAgent],
}

/// Everything a planner sees in one tick.
#[derive(Debug, Clone, Copy)]
pub struct PlanInput<'a> {
    /// Time of this tick (the planner's `dt` is the difference to the previous one).
    pub now: Timestamp,
    /// Cooperative teams; SNCF and TVNC take exactly one.
    pub teams: &'a [TeamInput<'a>],
    /// Singular agents every team must avoid.
    pub singular: &'a [SingularAgent],
}

/// What an agent is doing this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Sliding along its streamline with the team's common `phi` rate (planners without
    /// streamlines, such as the ORCA baseline, report their normal law as this phase).
    Flow,
    /// Inside an exclusion zone at replan, moving radially out before it joins the flow (§2.5).
    Escaping,
    /// Flying straight to its goal because the way is clear (TVNC/TVC, §2.7).
    Approach,
    /// At its goal.
    Arrived,
}

/// Desired state of one agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Which agent.
    pub id: AgentId,
    /// Its team.
    pub team: TeamId,
    /// Desired position, metres, world frame (z up).
    pub position: Point3,
    /// Velocity feed-forward, metres per second, world frame.
    pub velocity: Point3,
    /// What the agent is doing.
    pub phase: Phase,
}

/// Which planner produced a plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Stationary non-concurrent failures (Algorithm 2).
    Sncf,
    /// Time-varying non-cooperative agents (Algorithm 3).
    Tvnc,
    /// Time-varying cooperative teams (Algorithm 4).
    Tvc,
    /// Stationary obstacle-laden environment (Algorithm 5, [`SolePlanner`](crate::SolePlanner)).
    Sole,
    /// Optimal reciprocal collision avoidance baseline ([`OrcaPlanner`](crate::OrcaPlanner)).
    Orca,
}

/// Per-team diagnostics of one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct TeamDiagnostics {
    /// Which team.
    pub team: TeamId,
    /// `beta_l`: whether the singular agents are in this team's field.
    pub beta: bool,
    /// Bulk direction `theta_l`, radians, world frame (counter-clockwise from +x).
    pub theta_rad: f64,
    /// Common `phi` rate used this tick, metres per second in the `(phi, psi)` plane.
    pub phi_rate: f64,
    /// Number of exclusion bodies in the field (after merging).
    pub bodies: usize,
    /// Whether the field was rebuilt and the formation re-mapped this tick.
    pub replanned: bool,
    /// The Theorem 1 certificate, on replan ticks.
    pub certificate: Option<Certificate>,
    /// Newton iterations, summed over the team's agents.
    pub newton_iterations: u32,
    /// Largest Newton iteration count of one agent.
    pub newton_iterations_max: u32,
}

/// Something the caller should know; the plan is still safe to fly.
#[derive(Debug, Clone, PartialEq)]
pub enum Warning {
    /// An agent's `psi` was on (or near) a dividing streamline and was moved to one side (§2.3).
    Nudged {
        /// Which agent.
        agent: AgentId,
        /// `psi` change, metres.
        dpsi: f64,
    },
    /// An agent was inside an exclusion zone at replan and is escaping radially (§2.5).
    InsideZone {
        /// Which agent.
        agent: AgentId,
        /// Its distance inside the zone, metres.
        depth: f64,
    },
    /// The common `phi` rate was reduced to honour the speed limit (§2.4).
    SpeedLimited {
        /// Which team.
        team: TeamId,
        /// Rate used, metres per second in the `(phi, psi)` plane.
        phi_rate: f64,
    },
    /// The inverse map failed for an agent; the team held its planned positions this tick.
    NewtonFailed {
        /// Which agent.
        agent: AgentId,
        /// The error.
        error: NewtonError,
    },
    /// A planned step came closer to a disc than the check tolerance; the team held.
    StepRejected {
        /// Which agent.
        agent: AgentId,
        /// Signed clearance of the step to the nearest disc, metres.
        clearance: f64,
    },
    /// The field could not be built (image iteration failed); the team held.
    FieldFailed {
        /// Which team.
        team: TeamId,
        /// What went wrong.
        error: FieldError,
    },
    /// Exclusion discs close enough to need one enclosing disc were merged.
    Merged {
        /// Which team's field.
        team: TeamId,
        /// Singular agents inside the merged disc.
        agents: Vec<AgentId>,
        /// Radius of the enclosing disc, metres.
        radius: f64,
    },
    /// The certificate does not prove separation (`d_min` bound below `2 (eta + mu)`).
    CertificateFailed {
        /// Which team.
        team: TeamId,
        /// The bound, metres.
        bound: f64,
        /// The requirement `2 (eta + mu)`, metres.
        required: f64,
    },
    /// A measured position is further from the planned one than the tracking bound `eta`.
    TrackingError {
        /// Which agent.
        agent: AgentId,
        /// Distance, metres.
        error: f64,
    },
    /// Two planned positions of different agents came closer than `2 (eta + mu)` (run-time
    /// separation monitor, notes §2.8).
    Separation {
        /// One agent.
        a: AgentId,
        /// The other agent.
        b: AgentId,
        /// Planned distance, metres (horizontal).
        distance: f64,
    },
    /// A singular agent was reported to the SOLE planner, whose grid is meshed once around the
    /// stationary obstacles and cannot wrap it; the team held this tick.
    SingularNotWrapped {
        /// The singular agent.
        agent: AgentId,
    },
    /// The SOLE map refused a step (the swept line's clearance check or the map failed); the
    /// team held this tick.
    SoleStepFailed {
        /// The agent whose step failed (the first moving agent when the error names none).
        agent: AgentId,
        /// The error; an agent index in it is the agent's place in its team's list.
        error: SoleError,
    },
}

/// Diagnostics of one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostics {
    /// Which planner.
    pub mode: Mode,
    /// One entry per team, in input order.
    pub teams: Vec<TeamDiagnostics>,
    /// Warnings raised this tick.
    pub warnings: Vec<Warning>,
    /// SOLE only: mesh summary and placement clearances (`None` in [`Plan::new`]; other
    /// planners leave it untouched).
    pub sole: Option<SoleDiagnostics>,
}

/// The planner's output for one tick. Reused between ticks to avoid allocation.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Time the plan is for.
    pub now: Timestamp,
    /// One setpoint per cooperative agent, teams in input order, agents in input order.
    pub setpoints: Vec<Setpoint>,
    /// What happened.
    pub diagnostics: Diagnostics,
}

impl Plan {
    /// An empty plan for `mode`.
    pub fn new(mode: Mode) -> Self {
        Plan {
            now: Timestamp::ZERO,
            setpoints: Vec::new(),
            diagnostics: Diagnostics {
                mode,
                teams: Vec::new(),
                warnings: Vec::new(),
                sole: None,
            },
        }
    }

    /// The setpoint of `id`, if planned.
    pub fn setpoint(&self, id: AgentId) -> Option<&Setpoint> {
        self.setpoints.iter().find(|s| s.id == id)
    }
}

/// Input the planner refuses.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PlanError {
    /// The mode needs a different number of teams.
    #[error("{mode:?} plans {expected} team(s), got {got}")]
    TeamCount {
        /// The planner's mode.
        mode: Mode,
        /// What it plans ("1", "at least 1").
        expected: &'static str,
        /// How many were given.
        got: usize,
    },
    /// An agent id appears twice (in a team, across teams, or as both team and singular).
    #[error("{0} appears more than once")]
    DuplicateAgent(AgentId),
    /// A position, goal or radius is not finite (or a radius not positive).
    #[error("{0}: position, goal or radius is not finite/positive")]
    InvalidAgent(AgentId),
    /// Time went backwards.
    #[error("tick at {now:?} is before the previous tick at {previous:?}")]
    TimeWentBackwards {
        /// This tick.
        now: Timestamp,
        /// The previous one.
        previous: Timestamp,
    },
    /// SOLE cannot place an agent: it starts inside an obstacle, outside every channel, or on a
    /// grid line that does not clear the obstacles by `mu + eta`.
    #[error("{agent} cannot be placed on the SOLE map: {error}")]
    Sole {
        /// The agent.
        agent: AgentId,
        /// Why; an agent index in it is the agent's place in its team's list.
        error: SoleError,
    },
}

/// A planner behind which every mode sits.
pub trait Planner {
    /// Which mode this is.
    fn mode(&self) -> Mode;

    /// Plan one tick into `out` (cleared first).
    fn tick(&mut self, input: &PlanInput<'_>, out: &mut Plan) -> Result<(), PlanError>;
}

/// Reject duplicate ids and non-finite values; shared by all planners.
pub(crate) fn validate(input: &PlanInput<'_>) -> Result<(), PlanError> {
    let mut ids: Vec<AgentId> = Vec::new();
    for team in input.teams {
        for a in team.agents {
            if !(a.position.is_finite() && a.goal.is_finite()) {
                return Err(PlanError::InvalidAgent(a.id));
            }
            ids.push(a.id);
        }
    }
    for s in input.singular {
        if !(s.position.is_finite() && s.radius.is_finite() && s.radius > 0.0) {
            return Err(PlanError::InvalidAgent(s.id));
        }
        ids.push(s.id);
    }
    ids.sort_unstable();
    for w in ids.windows(2) {
        if w[0] == w[1] {
            return Err(PlanError::DuplicateAgent(w[0]));
        }
    }
    Ok(())
}
