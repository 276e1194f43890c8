//! The SOLE planner: Algorithm 5 behind the [`Planner`] trait.
//!
//! The arena is meshed once, at construction ([`SoleMap::build`]); the obstacles are inflated by
//! the `mu + eta` of the [`FlowConfig`] (which replaces the margins of the [`SoleOptions`] given).
//! Each tick:
//!
//! - **Placement** (Algorithm 5 lines 7-9, with the typo of line 7 fixed, notes §2.9): an agent
//!   seen for the first time is mapped from its measured position to `(phi, psi)` in its channel,
//!   and its whole grid line is verified to clear every obstacle by `mu + eta`
//!   ([`SoleMap::place_agents`]). A start inside an obstacle, outside every channel or on a line
//!   that cannot be certified is refused with [`PlanError::Sole`] naming the agent; the planner is
//!   then left as it was before the tick. The guaranteed clearance of each agent's line is kept
//!   in [`SoleDiagnostics::placements`].
//! - **Advance** (lines 12-15): every agent keeps its `psi` (its grid line) and the whole team
//!   advances `phi` by one common `r dt`, so the formation is rigid in the planning plane. The
//!   physical speed of an agent is `r |d(x, y)/dphi|`, and that stretch is far from 1 on lines
//!   that hug a boundary step (up to about 8 on the paper's arena), so `r` starts at
//!   `min(v, 0.98 v_max / max stretch)` over the moving agents and is cut (up to
//!   [`RATE_ATTEMPTS`] times) while any agent's feed-forward speed at the end of the step, or
//!   its step length over `dt`, still exceeds `v_max`. If that does not settle, the team holds.
//! - **Arrival**: an agent whose `phi` reaches the end of its channel (`X_max` in the channel
//!   frame) is [`Phase::Arrived`] and holds there; the others continue at the common rate. SOLE
//!   agents fly their grid line to the channel's end: [`TeamAgent::goal`](crate::TeamAgent::goal)
//!   is not used (the station's scenario validation checks that each goal is downstream in the
//!   start's channel).
//! - **Output**: desired position and velocity feed-forward `d(x, y)/dphi r` from the C1
//!   (bicubic Hermite) map, altitude held from entry; a run-time monitor warns about planned
//!   pairs closer than `2 (eta + mu)` ([`Warning::Separation`]): SOLE has no Theorem 1, and two
//!   grid lines of one channel may come close where the channel narrows.
//!
//! **Singular agents.** SOLE is the stationary mode: the grid is meshed once around the obstacles
//! given at construction and cannot wrap an agent that fails or appears at run time (remeshing
//! takes tens of milliseconds and would move every agent's line). If the input carries singular
//! agents, the team holds its planned positions (zero rate, zero feed-forward) and every one of
//! them raises [`Warning::SingularNotWrapped`]; the team resumes when they are gone. The
//! station's scenario validation already refuses scripted failures in SOLE, so this is a last
//! line of defence, not a mode of operation: use SNCF, TVNC or TVC for scenarios with failures.
//!
//! Deterministic: the same construction and inputs give bit-identical plans.
//!
//! ```
//! use streamline_core::Timestamp;
//! use streamline_flow::sole::{Arena, MeshOptions, Obstacle, Point, SoleOptions, SolePlanner};
//! use streamline_flow::{
//!     AgentId, FlowConfig, Phase, Plan, PlanInput, Planner, Point3, TeamAgent, TeamId, TeamInput,
//! };
//!
//! let options = SoleOptions {
//!     mesh: MeshOptions { nodes_phi: 41, nodes_psi: 9, ..MeshOptions::default() },
//!     ..SoleOptions::default()
//! };
//! let obstacles = [Obstacle::diamond(Point::new(0.0, 0.0), 0.3, 0.3)];
//! let arena = Arena::new(-2.5, 2.5, -2.5, 2.5);
//! let mut planner = SolePlanner::new(&arena, &obstacles, &options, FlowConfig::default())?;
//! let mut agents = [TeamAgent {
//!     id: AgentId(1),
//!     position: Point3::new(-2.4, 0.5, 1.0),
//!     goal: Point3::new(2.4, 0.5, 1.0),
//! }];
//! let mut plan = Plan::new(planner.mode());
//! for k in 0..400u64 {
//!     let teams = [TeamInput { id: TeamId(1), agents: &agents }];
//!     let input = PlanInput { now: Timestamp::from_millis(50 * k), teams: &teams, singular: &[] };
//!     planner.tick(&input, &mut plan).unwrap();
//!     agents[0].position = plan.setpoints[0].position;
//! }
//! assert_eq!(plan.setpoints[0].phase, Phase::Arrived);
//! assert!((plan.setpoints[0].position.x - 2.5).abs() < 1e-9);
//! let sole = plan.diagnostics.sole.as_ref().unwrap();
//! assert!(sole.min_clearance_m >= sole.required_clearance_m);
//! # Ok::<(), streamline_flow::sole::SoleError>(())
//! ```

use super::map::{Clearance, PlanningPoint, SoleMap};
use super::mesh::MeshReport;
use super::{Arena, Obstacle, Point, SoleError, SoleOptions};
use crate::geom::Point3;
use crate::planner::{
    AgentId, Mode, Phase, Plan, PlanError, PlanInput, Planner, Setpoint, TeamAgent,
    TeamDiagnostics, TeamId, Warning, validate,
};
use crate::sncf::step_dt;
use crate::team::FlowConfig;
use streamline_core::Timestamp;

/// How many times one tick may cut the common `phi` rate to honour the speed limit before the
/// team holds instead. Each cut scales the rate by `0.99 v_max / fastest`, so one or two suffice
/// in practice.
pub const RATE_ATTEMPTS: usize = 8;

/// How one channel's grid was solved (a summary of its [`MeshReport`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelSummary {
    /// Channel index (0 = bottom channel).
    pub channel: usize,
    /// Multigrid levels used (1 = no coarsening).
    pub levels: usize,
    /// Iterations on the finest grid (SOR sweeps or V-cycles).
    pub iterations: usize,
    /// Smoothing sweeps on the finest grid.
    pub fine_sweeps: usize,
    /// All sweeps on all levels, in finest-grid sweep equivalents.
    pub work_units: f64,
    /// Solve attempts (2 when a stalled multigrid solve was restarted).
    pub attempts: usize,
    /// Largest node displacement of the last iteration, metres.
    pub max_update_m: f64,
    /// Largest Jacobi correction of the final grid, metres.
    pub residual_m: f64,
    /// Smallest cell Jacobian of the final grid, dimensionless.
    pub min_jacobian: f64,
}

impl ChannelSummary {
    fn new(channel: usize, r: &MeshReport) -> Self {
        ChannelSummary {
            channel,
            levels: r.levels,
            iterations: r.iterations,
            fine_sweeps: r.fine_sweeps,
            work_units: r.work_units,
            attempts: r.attempts,
            max_update_m: r.max_update_m,
            residual_m: r.residual_m,
            min_jacobian: r.min_jacobian,
        }
    }
}

/// The verified clearance of one agent's grid line, taken when it was placed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacementClearance {
    /// Which agent.
    pub agent: AgentId,
    /// Its channel (0 = bottom channel).
    pub channel: usize,
    /// Its grid line `psi`, metres (planning plane).
    pub psi_m: f64,
    /// The whole line's clearance to the uninflated obstacles.
    pub clearance: Clearance,
}

/// SOLE-specific diagnostics, carried in [`Diagnostics::sole`](crate::Diagnostics::sole).
#[derive(Debug, Clone, PartialEq)]
pub struct SoleDiagnostics {
    /// One summary per channel, bottom to top.
    pub channels: Vec<ChannelSummary>,
    /// The mesh's convergence tolerance (largest node update), metres.
    pub mesh_tolerance_m: f64,
    /// One entry per planned agent, in the order of the team's input.
    pub placements: Vec<PlacementClearance>,
    /// Smallest guaranteed line clearance over the planned agents, metres (infinite without
    /// agents or obstacles).
    pub min_clearance_m: f64,
    /// The agent attaining `min_clearance_m`.
    pub min_clearance_agent: Option<AgentId>,
    /// The required clearance `mu + eta`, metres; placement refuses lines below it.
    pub required_clearance_m: f64,
}

/// Planned state of one agent.
#[derive(Debug, Clone, Copy, PartialEq)]
struct AgentState {
    id: AgentId,
    planning: PlanningPoint,
    /// Planned position, metres, world frame.
    position: Point,
    /// Held altitude, metres.
    altitude: f64,
    /// Velocity feed-forward of the last tick, metres per second, world frame.
    velocity: Point,
    /// `|d(x, y)/dphi|` at `planning`, dimensionless.
    stretch: f64,
    arrived: bool,
    placement: PlacementClearance,
}

/// The SOLE planner (Algorithm 5); see the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct SolePlanner {
    cfg: FlowConfig,
    map: SoleMap,
    theta: f64,
    obstacles: usize,
    team: Option<TeamId>,
    agents: Vec<AgentState>,
    diag: SoleDiagnostics,
    last: Option<Timestamp>,
}

impl SolePlanner {
    /// Meshes the arena and builds the planner. `arena` is in the channel frame (the world
    /// rotated by `options.theta_rad`), obstacles in the world frame. The speed `v`, speed limit,
    /// `mu` and `eta` come from `cfg`; `cfg`'s `mu` and `eta` replace `options`' margins, so the
    /// obstacles are inflated by exactly the margins the planner is certified against.
    ///
    /// Errors: every [`SoleMap::build`] error (a pinched channel, a folded cell, a mesh that did
    /// not converge, ...), and [`SoleError::InvalidOptions`] for a speed that is not finite and
    /// at least zero, or a speed limit or `max_dt` that is not finite and positive.
    pub fn new(
        arena: &Arena,
        obstacles: &[Obstacle],
        options: &SoleOptions,
        cfg: FlowConfig,
    ) -> Result<Self, SoleError> {
        if !(cfg.speed_mps.is_finite() && cfg.speed_mps >= 0.0) {
            return Err(SoleError::InvalidOptions(
                "speed must be finite and at least 0",
            ));
        }
        if !(cfg.speed_limit_mps.is_finite() && cfg.speed_limit_mps > 0.0) {
            return Err(SoleError::InvalidOptions(
                "speed limit must be finite and positive",
            ));
        }
        if !(cfg.max_dt_s.is_finite() && cfg.max_dt_s > 0.0) {
            return Err(SoleError::InvalidOptions(
                "max dt must be finite and positive",
            ));
        }
        let options = SoleOptions {
            agent_radius_m: cfg.agent_radius_m,
            tracking_error_m: cfg.tracking_error_m,
            ..options.clone()
        };
        let map = SoleMap::build(arena, obstacles, &options)?;
        let channels = (0..map.channel_count())
            .filter_map(|j| map.report(j).map(|r| ChannelSummary::new(j, r)))
            .collect();
        let diag = SoleDiagnostics {
            channels,
            mesh_tolerance_m: options.mesh.tolerance_m,
            placements: Vec::new(),
            min_clearance_m: f64::INFINITY,
            min_clearance_agent: None,
            required_clearance_m: map.required_clearance_m(),
        };
        Ok(SolePlanner {
            cfg,
            map,
            theta: options.theta_rad,
            obstacles: obstacles.len(),
            team: None,
            agents: Vec::new(),
            diag,
            last: None,
        })
    }

    /// The settings.
    pub fn config(&self) -> &FlowConfig {
        &self.cfg
    }

    /// The meshed map.
    pub fn map(&self) -> &SoleMap {
        &self.map
    }

    /// The SOLE diagnostics as of the last tick (mesh summary, placement clearances).
    pub fn sole_diagnostics(&self) -> &SoleDiagnostics {
        &self.diag
    }

    /// The planned planning point of `id`, if it is in the plan.
    pub fn planning(&self, id: AgentId) -> Option<PlanningPoint> {
        self.agents.iter().find(|a| a.id == id).map(|a| a.planning)
    }

    /// Places one agent (index `index` in its team's list); errors name it.
    fn place(&self, index: usize, a: &TeamAgent) -> Result<AgentState, PlanError> {
        let err = |e: SoleError| PlanError::Sole {
            agent: a.id,
            error: with_agent_index(e, index),
        };
        let start = Point::new(a.position.x, a.position.y);
        let planning = self
            .map
            .place_agents(&[start])
            .map_err(err)?
            .first()
            .copied()
            .ok_or(PlanError::Sole {
                agent: a.id,
                error: SoleError::OutsidePlanningSpace,
            })?;
        let clearance = self.map.line_clearance(&planning).map_err(err)?;
        let f = self.map.forward(&planning).map_err(err)?;
        Ok(AgentState {
            id: a.id,
            planning,
            position: f.position,
            altitude: a.position.z,
            velocity: Point::new(0.0, 0.0),
            stretch: f.d_dphi.norm(),
            arrived: false,
            placement: PlacementClearance {
                agent: a.id,
                channel: planning.channel,
                psi_m: planning.psi_m,
                clearance,
            },
        })
    }

    /// This tick's agents: known ones keep their plan, new ones are placed, missing ones are
    /// dropped; order follows the input. Returns the agents and whether any was placed; warns
    /// when a measured position strays further than `eta` from the plan.
    fn sync(
        &self,
        previous: &[AgentState],
        input: &[TeamAgent],
        warnings: &mut Vec<Warning>,
    ) -> Result<(Vec<AgentState>, bool), PlanError> {
        let mut next = Vec::with_capacity(input.len());
        let mut placed = false;
        for (index, a) in input.iter().enumerate() {
            // Usually the same agents in the same order as last tick.
            let known = match previous.get(index) {
                Some(s) if s.id == a.id => Some(s),
                _ => previous.iter().find(|s| s.id == a.id),
            };
            match known {
                Some(s) => {
                    let err = (a.position.x - s.position.x).hypot(a.position.y - s.position.y);
                    if err > self.cfg.tracking_error_m {
                        warnings.push(Warning::TrackingError {
                            agent: a.id,
                            error: err,
                        });
                    }
                    next.push(*s);
                }
                None => {
                    next.push(self.place(index, a)?);
                    placed = true;
                }
            }
        }
        Ok((next, placed))
    }

    /// The common `phi` rate and the resulting motions of the moving agents `moving` (indices
    /// into `agents`), or a hold (rate 0, no motions); warns when the rate is below `v`
    /// ([`Warning::SpeedLimited`], rate 0 when no cut settled) or the map refused the step.
    fn advance(
        &self,
        team: TeamId,
        agents: &[AgentState],
        moving: &[usize],
        dt: f64,
        warnings: &mut Vec<Warning>,
    ) -> (f64, Vec<super::AgentMotion>) {
        let limit = self.cfg.speed_limit_mps;
        let stretch = moving
            .iter()
            .filter_map(|&i| agents.get(i))
            .map(|a| a.stretch)
            .fold(0.0f64, f64::max);
        let mut rate = self.cfg.speed_mps;
        if stretch > 0.0 {
            rate = rate.min(0.98 * limit / stretch);
        }
        if !(dt > 0.0 && rate > 0.0) || moving.is_empty() {
            return (0.0, Vec::new());
        }
        let points: Vec<PlanningPoint> = moving
            .iter()
            .filter_map(|&i| agents.get(i))
            .map(|a| a.planning)
            .collect();
        for _ in 0..RATE_ATTEMPTS {
            let motions = match self.map.advance(&points, rate * dt, dt) {
                Ok(m) => m,
                Err(e) => {
                    let k = agent_index(&e).unwrap_or(0);
                    let agent = moving
                        .get(k)
                        .and_then(|&i| agents.get(i))
                        .or(agents.first())
                        .map_or(AgentId(0), |a| a.id);
                    let index = moving.get(k).copied().unwrap_or(0);
                    warnings.push(Warning::SoleStepFailed {
                        agent,
                        error: with_agent_index(e, index),
                    });
                    return (0.0, Vec::new());
                }
            };
            let fastest = moving
                .iter()
                .zip(&motions)
                .filter_map(|(&i, m)| agents.get(i).map(|a| (a, m)))
                .map(|(a, m)| {
                    let step = m.position.sub(a.position).norm() / dt;
                    step.max(m.velocity_mps.norm())
                })
                .fold(0.0f64, f64::max);
            if fastest <= limit * (1.0 + 1e-9) {
                if rate < self.cfg.speed_mps * (1.0 - 1e-12) {
                    warnings.push(Warning::SpeedLimited {
                        team,
                        phi_rate: rate,
                    });
                }
                return (rate, motions);
            }
            rate *= 0.99 * limit / fastest;
        }
        warnings.push(Warning::SpeedLimited {
            team,
            phi_rate: 0.0,
        });
        (0.0, Vec::new())
    }

    fn refresh_placements(&mut self) {
        self.diag.placements.clear();
        self.diag
            .placements
            .extend(self.agents.iter().map(|a| a.placement));
        self.diag.min_clearance_m = f64::INFINITY;
        self.diag.min_clearance_agent = None;
        for p in &self.diag.placements {
            if p.clearance.guaranteed_m < self.diag.min_clearance_m {
                self.diag.min_clearance_m = p.clearance.guaranteed_m;
                self.diag.min_clearance_agent = Some(p.agent);
            }
        }
    }
}

/// The agent index a [`SoleError`] carries, if any.
fn agent_index(e: &SoleError) -> Option<usize> {
    match e {
        SoleError::AgentInObstacle { agent, .. }
        | SoleError::AgentOutsideChannels { agent, .. }
        | SoleError::InsufficientClearance { agent, .. } => Some(*agent),
        _ => None,
    }
}

/// `e` with its agent index (if it has one) replaced by `index`, the agent's place in its
/// team's list (the map numbers agents in the slice it is given).
fn with_agent_index(e: SoleError, index: usize) -> SoleError {
    match e {
        SoleError::AgentInObstacle { obstacle, .. } => SoleError::AgentInObstacle {
            agent: index,
            obstacle,
        },
        SoleError::AgentOutsideChannels { x_m, y_m, .. } => SoleError::AgentOutsideChannels {
            agent: index,
            x_m,
            y_m,
        },
        SoleError::InsufficientClearance {
            obstacle,
            clearance_m,
            required_m,
            phi_m,
            ..
        } => SoleError::InsufficientClearance {
            agent: index,
            obstacle,
            clearance_m,
            required_m,
            phi_m,
        },
        other => other,
    }
}

impl Planner for SolePlanner {
    fn mode(&self) -> Mode {
        Mode::Sole
    }

    /// Plans one tick (see the module docs). On error the planner is unchanged.
    fn tick(&mut self, input: &PlanInput<'_>, out: &mut Plan) -> Result<(), PlanError> {
        validate(input)?;
        let [team_in] = input.teams else {
            return Err(PlanError::TeamCount {
                mode: Mode::Sole,
                expected: "1",
                got: input.teams.len(),
            });
        };
        let mut last = self.last;
        let dt = step_dt(&mut last, input.now, self.cfg.max_dt_s)?;
        let mut warnings = Vec::new();
        // A new team starts from scratch; `self` is only changed once placement succeeded.
        let previous: &[AgentState] = if self.team == Some(team_in.id) {
            &self.agents
        } else {
            &[]
        };
        let (mut agents, placed) = self.sync(previous, team_in.agents, &mut warnings)?;
        self.team = Some(team_in.id);
        self.last = last;

        let moving: Vec<usize> = (0..agents.len()).filter(|&i| !agents[i].arrived).collect();
        let rate = if input.singular.is_empty() {
            let (rate, motions) = self.advance(team_in.id, &agents, &moving, dt, &mut warnings);
            for a in agents.iter_mut() {
                a.velocity = Point::new(0.0, 0.0);
            }
            for (&i, m) in moving.iter().zip(&motions) {
                let Some(a) = agents.get_mut(i) else { continue };
                a.planning = m.planning;
                a.position = m.position;
                a.velocity = m.velocity_mps;
                a.arrived = m.arrived;
                a.stretch = self
                    .map
                    .forward(&m.planning)
                    .map_or(a.stretch, |f| f.d_dphi.norm());
            }
            rate
        } else {
            for s in input.singular {
                warnings.push(Warning::SingularNotWrapped { agent: s.id });
            }
            for a in agents.iter_mut() {
                a.velocity = Point::new(0.0, 0.0);
            }
            0.0
        };
        self.agents = agents;
        self.refresh_placements();

        out.now = input.now;
        out.diagnostics.mode = Mode::Sole;
        out.diagnostics.teams.clear();
        out.diagnostics.warnings = warnings;
        out.setpoints.clear();
        out.setpoints.extend(self.agents.iter().map(|a| Setpoint {
            id: a.id,
            team: team_in.id,
            position: Point3::new(a.position.x, a.position.y, a.altitude),
            velocity: Point3::new(a.velocity.x, a.velocity.y, 0.0),
            phase: if a.arrived {
                Phase::Arrived
            } else {
                Phase::Flow
            },
        }));
        out.diagnostics.teams.push(TeamDiagnostics {
            team: team_in.id,
            // The obstacles are in the field (the paper's Table: beta = 1 in SOLE).
            beta: true,
            theta_rad: self.theta,
            phi_rate: rate,
            bodies: self.obstacles,
            replanned: placed,
            certificate: None,
            newton_iterations: 0,
            newton_iterations_max: 0,
        });
        match &mut out.diagnostics.sole {
            Some(d) => d.clone_from(&self.diag),
            None => out.diagnostics.sole = Some(self.diag.clone()),
        }
        crate::tv::monitor(
            &out.setpoints,
            &[],
            &self.cfg,
            &mut out.diagnostics.warnings,
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::{SingularAgent, TeamInput};
    use crate::sole::MeshOptions;

    /// One diamond in a small arena, meshed coarsely: two channels.
    fn small() -> SolePlanner {
        let options = SoleOptions {
            mesh: MeshOptions {
                nodes_phi: 41,
                nodes_psi: 9,
                ..MeshOptions::default()
            },
            ..SoleOptions::default()
        };
        SolePlanner::new(
            &Arena::new(-2.5, 2.5, -2.5, 2.5),
            &[Obstacle::diamond(Point::new(0.0, 0.0), 0.3, 0.3)],
            &options,
            FlowConfig::default(),
        )
        .expect("meshes")
    }

    fn agent(id: u32, x: f64, y: f64) -> TeamAgent {
        TeamAgent {
            id: AgentId(id),
            position: Point3::new(x, y, 1.0),
            goal: Point3::new(2.4, y, 1.0),
        }
    }

    fn tick(
        p: &mut SolePlanner,
        ms: u64,
        agents: &[TeamAgent],
        singular: &[SingularAgent],
    ) -> Plan {
        let teams = [TeamInput {
            id: TeamId(1),
            agents,
        }];
        let mut plan = Plan::new(p.mode());
        p.tick(
            &PlanInput {
                now: Timestamp::from_millis(ms),
                teams: &teams,
                singular,
            },
            &mut plan,
        )
        .expect("tick");
        plan
    }

    #[test]
    fn margins_come_from_the_flow_config() {
        let cfg = FlowConfig {
            agent_radius_m: 0.07,
            tracking_error_m: 0.02,
            ..FlowConfig::default()
        };
        let options = SoleOptions {
            agent_radius_m: 0.5,
            tracking_error_m: 0.5,
            mesh: MeshOptions {
                nodes_phi: 41,
                nodes_psi: 9,
                ..MeshOptions::default()
            },
            ..SoleOptions::default()
        };
        let p = SolePlanner::new(
            &Arena::new(-2.5, 2.5, -2.5, 2.5),
            &[Obstacle::diamond(Point::new(0.0, 0.0), 0.3, 0.3)],
            &options,
            cfg,
        )
        .expect("meshes");
        assert!((p.map().required_clearance_m() - 0.09).abs() < 1e-15);
        assert!((p.sole_diagnostics().required_clearance_m - 0.09).abs() < 1e-15);
    }

    #[test]
    fn invalid_speeds_are_refused() {
        for cfg in [
            FlowConfig {
                speed_mps: -0.1,
                ..FlowConfig::default()
            },
            FlowConfig {
                speed_limit_mps: 0.0,
                ..FlowConfig::default()
            },
            FlowConfig {
                max_dt_s: f64::NAN,
                ..FlowConfig::default()
            },
        ] {
            let r = SolePlanner::new(
                &Arena::new(-2.5, 2.5, -2.5, 2.5),
                &[],
                &SoleOptions::default(),
                cfg,
            );
            assert!(matches!(r, Err(SoleError::InvalidOptions(_))), "{r:?}");
        }
    }

    #[test]
    fn error_indices_are_rewritten_to_the_team_index() {
        let e = with_agent_index(
            SoleError::AgentInObstacle {
                agent: 0,
                obstacle: 3,
            },
            5,
        );
        assert_eq!(
            e,
            SoleError::AgentInObstacle {
                agent: 5,
                obstacle: 3
            }
        );
        assert_eq!(agent_index(&e), Some(5));
        assert_eq!(
            with_agent_index(SoleError::InvalidArena, 5),
            SoleError::InvalidArena
        );
    }

    #[test]
    fn first_tick_holds_then_the_team_moves_at_one_rate() {
        let mut p = small();
        let agents = [agent(1, -2.4, 1.0), agent(2, -2.0, -1.0)];
        let first = tick(&mut p, 0, &agents, &[]);
        assert!(first.diagnostics.teams[0].replanned);
        assert_eq!(first.diagnostics.teams[0].phi_rate, 0.0);
        let q0: Vec<PlanningPoint> = agents
            .iter()
            .map(|a| p.planning(a.id).expect("planned"))
            .collect();
        let second = tick(&mut p, 10, &agents, &[]);
        assert!(!second.diagnostics.teams[0].replanned);
        let rate = second.diagnostics.teams[0].phi_rate;
        assert!(rate > 0.0 && rate <= 0.3);
        for (a, q) in agents.iter().zip(&q0) {
            let q1 = p.planning(a.id).expect("planned");
            assert_eq!(q1.psi_m, q.psi_m);
            assert!((q1.phi_m - q.phi_m - rate * 0.01).abs() < 1e-12);
        }
    }

    #[test]
    fn a_singular_agent_holds_the_team() {
        let mut p = small();
        let agents = [agent(1, -2.4, 1.0)];
        let _ = tick(&mut p, 0, &agents, &[]);
        let _ = tick(&mut p, 10, &agents, &[]);
        let before = p.planning(AgentId(1)).expect("planned");
        let s = [SingularAgent {
            id: AgentId(9),
            position: Point3::new(1.0, 1.0, 1.0),
            radius: 0.3,
            velocity: Point3::new(0.0, 0.0, 0.0),
        }];
        let held = tick(&mut p, 20, &agents, &s);
        assert_eq!(p.planning(AgentId(1)), Some(before));
        assert_eq!(held.setpoints[0].velocity, Point3::new(0.0, 0.0, 0.0));
        assert_eq!(held.diagnostics.teams[0].phi_rate, 0.0);
        assert!(
            held.diagnostics
                .warnings
                .contains(&Warning::SingularNotWrapped { agent: AgentId(9) })
        );
        let resumed = tick(&mut p, 30, &agents, &[]);
        assert!(resumed.diagnostics.teams[0].phi_rate > 0.0);
        assert!(p.planning(AgentId(1)).expect("planned").phi_m > before.phi_m);
    }
}
