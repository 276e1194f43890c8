//! ORCA baseline: optimal reciprocal collision avoidance (van den Berg, Guy, Lin, Manocha,
//! "Reciprocal n-body collision avoidance", 2011) through the `dodgy_2d` crate, behind the same
//! [`Planner`] trait as the flow modes so every scenario can be flown with either.
//!
//! Settings are shared with the flow planners through [`FlowConfig`]: every cooperative agent
//! is a disc of radius `mu + eta` (so two discs that never overlap are `2 (eta + mu)` apart,
//! the separation Theorem 1 asks of the flow), prefers the nominal speed `v` towards its goal
//! and is held to the same speed limit; `dt` comes from `now` and is clamped to `max_dt`
//! exactly as in SNCF. ORCA takes [`TeamAgent::goal`](crate::TeamAgent::goal) of every agent
//! from the start (SNCF's flow uses it only for the final approach, once an agent is clear of
//! the failed agents).
//!
//! Each tick, for every cooperative agent:
//! - preferred velocity: towards the goal at `v`, slowed so it does not overshoot within one
//!   step; zero once within [`OrcaOptions::arrival_tolerance_m`] (phase [`Phase::Arrived`];
//!   an arrived agent still moves aside for others);
//! - neighbours: the `max_neighbours` nearest teammates (any team) whose discs are within
//!   `neighbour_distance` of its own, by gap between discs, plus *every* singular agent within
//!   that distance. Teammates share the avoidance (reciprocal, responsibility 1 each);
//!   singular agents do not cooperate (responsibility 0), are discs of their exclusion radius
//!   `Delta_h`, and move with zero velocity or the velocity estimated from their last two
//!   reported positions ([`SingularMotion`]). So an agent's *disc* is kept outside the
//!   exclusion disc: centres at least `Delta_h + mu + eta` apart, stricter than the flow's
//!   "centre outside `Delta_h`";
//! - ORCA velocity: `dodgy_2d`'s linear program over the half-planes, with the velocity the
//!   planner commanded last tick as the agent's current velocity; if the neighbours constrain
//!   it, solved again with the preferred velocity turned slightly to the right
//!   ([`OrcaOptions::symmetry_break_rad`]), which keeps symmetric scenes from deadlocking;
//! - setpoint: desired position = measured position + velocity * `dt`, feed-forward = the ORCA
//!   velocity. Moving agents report [`Phase::Approach`]; an agent whose centre is inside an
//!   exclusion disc reports [`Phase::Escaping`] and a [`Warning::InsideZone`].
//!
//! Unlike the flow modes, ORCA is reactive: it plans from the *measured* positions every tick
//! and keeps only each agent's last velocity (and altitude at entry, as the flow does). Every
//! tick is a replan; the team diagnostics carry `beta` (any singular agent present), `theta`
//! as the direction of the summed goal offsets (as TVNC's Eq. `thetasecond`), the number of
//! singular agents as `bodies`, and zero for the flow-only numbers (`phi_rate`, Newton
//! iterations, no certificate). A run-time monitor warns about planned pairs closer than
//! `2 (eta + mu)` ([`Warning::Separation`]), as in the time-varying flow modes.
//!
//! Neighbour search is `O(N k)` per tick, as RVO2's k-d tree is: teammates sit in a grid of
//! small cells searched ring by ring outwards until nothing further out can be among the `k`
//! nearest; singular agents in a coarser grid of their own.
//!
//! Determinism: `dodgy_2d` works in `f32` and, in one degenerate case (two overlapping discs
//! whose relative velocity exactly equals their offset over the time step, e.g. two agents at
//! the same point at rest), picks a *random* direction (dodgy_2d 0.5.5: src/lib.rs,
//! `get_line_for_neighbour`). The planner detects that case before
//! calling it and moves the neighbour by [`DEGENERATE_OFFSET_M`] along a direction fixed by the
//! two ids (opposite for the two agents of the pair), so the library never draws a random
//! number and the same inputs give bit-identical plans. Geometry is handed to the library
//! relative to each agent (in `f64` first), so `f32` keeps millimetre precision far from the
//! origin.
//!
//! ```
//! use streamline_core::Timestamp;
//! use streamline_flow::{
//!     AgentId, FlowConfig, OrcaOptions, OrcaPlanner, Plan, PlanInput, Planner, Point3,
//!     SingularAgent, SncfPlanner, TeamAgent, TeamId, TeamInput,
//! };
//!
//! let agents = [TeamAgent {
//!     id: AgentId(1),
//!     position: Point3::new(-2.0, 0.0, 1.0),
//!     goal: Point3::new(2.0, 0.0, 1.0),
//! }];
//! let failed = [SingularAgent { id: AgentId(4), position: Point3::new(0.0, 0.0, 1.0), radius: 0.4 , velocity: Point3::new(0.0, 0.0, 0.0)}];
//! let teams = [TeamInput { id: TeamId(1), agents: &agents }];
//! let mut planners: [Box<dyn Planner>; 2] = [
//!     Box::new(SncfPlanner::new(FlowConfig::default(), 0.0)),
//!     Box::new(OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default())),
//! ];
//! for planner in &mut planners {
//!     let mut plan = Plan::new(planner.mode());
//!     let input = PlanInput { now: Timestamp::from_millis(0), teams: &teams, singular: &failed };
//!     planner.tick(&input, &mut plan).unwrap();
//!     assert_eq!(plan.setpoints.len(), 1);
//! }
//! ```

use crate::field::C64;
use crate::geom::Point3;
use crate::planner::{
    AgentId, Mode, Phase, Plan, PlanError, PlanInput, Planner, Setpoint, SingularAgent,
    TeamDiagnostics, Warning, validate,
};
use crate::sncf::step_dt;
use crate::team::FlowConfig;
use dodgy_2d::{Agent, AvoidanceOptions, Vec2};
use std::borrow::Cow;
use streamline_core::Timestamp;

/// How the planner models the motion of singular agents.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SingularMotion {
    /// At rest (failed agents in SNCF are latched where they failed).
    Static,
    /// Moving with the velocity estimated from their last two reported positions (zero on
    /// the first report), capped at [`MAX_SINGULAR_SPEED_MPS`].
    Estimated,
}

/// Options of the ORCA baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrcaOptions {
    /// ORCA time horizon `tau`, seconds: velocities are chosen collision-free for this long.
    pub time_horizon_s: f64,
    /// Largest gap between two discs for which they are neighbours, metres.
    pub neighbour_distance_m: f64,
    /// Most cooperative neighbours one agent avoids (nearest first); singular agents in range
    /// are always avoided and do not count.
    pub max_neighbours: usize,
    /// Distance to the goal within which an agent counts as arrived, metres.
    pub arrival_tolerance_m: f64,
    /// Motion model of singular agents.
    pub singular_motion: SingularMotion,
    /// Symmetry breaking, radians: when the neighbours constrain an agent (its ORCA velocity
    /// differs from the preferred one), the preferred velocity is turned clockwise (to the
    /// agent's right) by this angle and ORCA solved again. Plain ORCA deadlocks in exactly
    /// symmetric scenes (a head-on pair, an agent aimed at a disc's centre): the closest
    /// admissible velocity is then just a slower one, and the agents stop nose to nose. RVO2's
    /// examples break the tie with random noise; a fixed turn does it deterministically.
    /// Zero gives plain ORCA.
    pub symmetry_break_rad: f64,
    /// Added to every cooperative agent's disc radius `mu + eta`, metres. ORCA plans pairs
    /// down to exactly the sum of their radii, so with no margin the planned separation is
    /// `2 (eta + mu)` and the measured one, each agent within `eta` of its plan, only `2 mu`.
    /// A margin of `eta` keeps the measured separation at `2 (eta + mu)`. Zero: plain radii.
    pub radius_margin_m: f64,
}

impl Default for OrcaOptions {
    /// `tau = 2 s`, neighbours within 2 m (twice the distance two agents at the 0.5 m/s limit
    /// close in `tau`), at most 10 (RVO2's usual count), arrival within 1 cm (as
    /// [`GoalOptions`](crate::GoalOptions)), singular velocities estimated, symmetry broken
    /// by 0.1 rad (about 6 degrees), no radius margin.
    fn default() -> Self {
        OrcaOptions {
            time_horizon_s: 2.0,
            neighbour_distance_m: 2.0,
            max_neighbours: 10,
            arrival_tolerance_m: 0.01,
            singular_motion: SingularMotion::Estimated,
            symmetry_break_rad: 0.1,
            radius_margin_m: 0.0,
        }
    }
}

/// Distance a neighbour is moved in the degenerate case described in the module docs, metres.
pub const DEGENERATE_OFFSET_M: f64 = 1e-4;

/// Cap on an estimated singular-agent speed, metres per second: a position glitch must not
/// turn into an absurd velocity (a Crazyflie cannot fly this fast).
pub const MAX_SINGULAR_SPEED_MPS: f64 = 20.0;

/// Shortest time step handed to the library, seconds (it needs a positive one; on the first
/// tick `dt` is zero and `max_dt` is used instead).
const MIN_STEP_S: f64 = 1e-3;

/// Most rings of cells searched for teammates before scanning them all.
const MAX_RINGS: i64 = 64;

/// Largest speed handed to the library, metres per second; keeps `f32` arithmetic finite for
/// absurd configurations.
const MAX_SPEED_MPS: f64 = 1e4;

#[derive(Debug, Clone, Copy)]
struct CoopState {
    id: AgentId,
    /// Velocity commanded last tick, m/s, world frame.
    velocity: C64,
    /// Altitude held since the agent entered the plan, metres.
    altitude: f64,
}

#[derive(Debug, Clone, Copy)]
struct SingularState {
    id: AgentId,
    /// Last reported horizontal position, metres, world frame.
    position: C64,
    /// Estimated velocity, m/s, world frame.
    velocity: C64,
}

/// One disc in this tick's scene.
#[derive(Debug, Clone, Copy)]
struct Body {
    id: AgentId,
    z: C64,
    velocity: C64,
    radius: f64,
    singular: bool,
}

/// The ORCA baseline planner; see the module docs.
#[derive(Debug, Clone)]
pub struct OrcaPlanner {
    cfg: FlowConfig,
    opts: OrcaOptions,
    /// Cooperative agents of the last tick, sorted by id.
    coop: Vec<CoopState>,
    /// Singular agents of the last tick, sorted by id.
    singular: Vec<SingularState>,
    last: Option<Timestamp>,
}

impl OrcaPlanner {
    /// A planner with the flow planners' settings `cfg` (radius `mu + eta`, nominal speed,
    /// speed limit, `max_dt`) and ORCA's own `options`.
    pub fn new(cfg: FlowConfig, options: OrcaOptions) -> Self {
        OrcaPlanner {
            cfg,
            opts: options,
            coop: Vec::new(),
            singular: Vec::new(),
            last: None,
        }
    }

    /// The shared settings.
    pub fn config(&self) -> &FlowConfig {
        &self.cfg
    }

    /// The ORCA options.
    pub fn options(&self) -> &OrcaOptions {
        &self.opts
    }

    /// Radius of every cooperative agent's disc, `mu + eta` plus
    /// [`OrcaOptions::radius_margin_m`], metres.
    pub fn agent_radius(&self) -> f64 {
        self.cfg.agent_radius_m + self.cfg.tracking_error_m + self.opts.radius_margin_m.max(0.0)
    }

    /// Estimated velocity of singular agent `id` (m/s, world frame), once reported.
    pub fn singular_velocity(&self, id: AgentId) -> Option<Point3> {
        self.singular
            .binary_search_by_key(&id, |s| s.id)
            .ok()
            .and_then(|k| self.singular.get(k))
            .map(|s| Point3::from_xy(s.velocity, 0.0))
    }

    fn singular_bodies(&self, singular: &[SingularAgent], elapsed: Option<f64>) -> Vec<Body> {
        singular
            .iter()
            .map(|s| {
                let z = s.position.xy();
                let velocity = match self.opts.singular_motion {
                    SingularMotion::Static => C64::new(0.0, 0.0),
                    SingularMotion::Estimated => {
                        let prev = self
                            .singular
                            .binary_search_by_key(&s.id, |p| p.id)
                            .ok()
                            .and_then(|k| self.singular.get(k));
                        match (prev, elapsed) {
                            (Some(p), Some(t)) if t > 0.0 => cap((z - p.position) / t),
                            (Some(p), _) => p.velocity,
                            (None, _) => C64::new(0.0, 0.0),
                        }
                    }
                };
                Body {
                    id: s.id,
                    z,
                    velocity,
                    radius: s.radius,
                    singular: true,
                }
            })
            .collect()
    }
}

/// `v` scaled down to at most [`MAX_SINGULAR_SPEED_MPS`]; zero if not finite.
fn cap(v: C64) -> C64 {
    let n = v.norm();
    if !n.is_finite() {
        C64::new(0.0, 0.0)
    } else if n > MAX_SINGULAR_SPEED_MPS {
        v * (MAX_SINGULAR_SPEED_MPS / n)
    } else {
        v
    }
}

fn to_vec2(z: C64) -> Vec2 {
    Vec2::new(z.re as f32, z.im as f32)
}

/// Uniform grid over some bodies: `(cell x, cell y, body index)` sorted, so a column of cells
/// is one binary-searched run. Deterministic, no hashing.
pub(crate) struct Grid {
    pub(crate) cell: f64,
    keys: Vec<(i64, i64, usize)>,
    /// Bounding box of the occupied cells: `(min x, min y, max x, max y)`.
    bounds: (i64, i64, i64, i64),
    /// Largest radius of the bodies, metres.
    max_radius: f64,
}

impl Grid {
    /// A grid of cell size `cell` (metres) over `bodies`, which carry indices from `first`.
    fn new(bodies: &[Body], first: usize, cell: f64) -> Self {
        let mut grid = Self::over(bodies.iter().map(|b| b.z), first, cell);
        grid.max_radius = bodies.iter().map(|b| b.radius).fold(0.0, f64::max);
        grid
    }

    /// A grid of cell size `cell` (metres) over points (metres, world frame), which carry
    /// indices from `first`; radii zero.
    pub(crate) fn over(points: impl Iterator<Item = C64>, first: usize, cell: f64) -> Self {
        let mut keys: Vec<(i64, i64, usize)> = points
            .enumerate()
            .map(|(k, z)| {
                let (x, y) = Self::key(cell, z);
                (x, y, first + k)
            })
            .collect();
        keys.sort_unstable();
        let bounds = keys.iter().fold(
            (i64::MAX, i64::MAX, i64::MIN, i64::MIN),
            |(x0, y0, x1, y1), k| (x0.min(k.0), y0.min(k.1), x1.max(k.0), y1.max(k.1)),
        );
        Grid {
            cell,
            keys,
            bounds,
            max_radius: 0.0,
        }
    }

    /// The cell of `z`.
    pub(crate) fn key(cell: f64, z: C64) -> (i64, i64) {
        // `as` saturates (and maps NaN to 0), so any finite position has a cell.
        ((z.re / cell).floor() as i64, (z.im / cell).floor() as i64)
    }

    /// Append the bodies in column `x`, rows `y0..=y1`.
    pub(crate) fn column(&self, x: i64, y0: i64, y1: i64, out: &mut Vec<usize>) {
        let lo = self.keys.partition_point(|k| (k.0, k.1) < (x, y0));
        let hi = self.keys.partition_point(|k| (k.0, k.1) <= (x, y1));
        out.extend(self.keys.get(lo..hi).unwrap_or(&[]).iter().map(|k| k.2));
    }

    /// The `k` bodies nearest to `bodies[i]` by gap between discs (ties to the lower index),
    /// among those within `reach`, as `(gap, index)` sorted; `bodies` are the ones the grid was
    /// built on. Rings of cells are searched outwards until no body further out can beat the
    /// `k`-th found or be in reach; a reach that needs more than [`MAX_RINGS`] rings scans
    /// everyone instead.
    fn nearest(
        &self,
        bodies: &[Body],
        i: usize,
        reach: f64,
        k: usize,
        scratch: &mut Vec<usize>,
        out: &mut Vec<(f64, usize)>,
    ) {
        out.clear();
        let Some(me) = bodies.get(i) else { return };
        if k == 0 {
            return;
        }
        let by_gap = |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        let centre = Self::key(self.cell, me.z);
        let radii = me.radius + self.max_radius;
        let rings = ((reach + radii) / self.cell).ceil() + 1.0;
        let brute = rings > MAX_RINGS as f64;
        for r in 0i64.. {
            if r >= 1 {
                // Anything in ring r is more than r - 1 cells away.
                let lower = (r - 1) as f64 * self.cell - radii;
                let bound = match out.get(k - 1) {
                    Some(&(g, _)) => g.min(reach),
                    None => reach,
                };
                if lower > bound {
                    break;
                }
            }
            scratch.clear();
            if brute {
                scratch.extend(0..bodies.len());
            } else {
                self.ring(centre, r, scratch);
            }
            for &j in scratch.iter() {
                let Some(other) = bodies.get(j) else { continue };
                if j == i {
                    continue;
                }
                let gap = (other.z - me.z).norm() - me.radius - other.radius;
                if gap <= reach {
                    out.push((gap, j));
                }
            }
            if out.len() > k {
                out.select_nth_unstable_by(k - 1, by_gap);
                out.truncate(k);
            }
            if brute || r >= MAX_RINGS {
                break;
            }
            // The k-th (largest kept) at index k - 1 bounds the search.
            if out.len() == k {
                let worst = (0..k).max_by(|&a, &b| by_gap(&out[a], &out[b]));
                if let Some(m) = worst {
                    out.swap(m, k - 1);
                }
            }
        }
        out.sort_unstable_by(by_gap);
    }

    /// Append the bodies of the ring of cells at Chebyshev distance `r` from `centre` (the
    /// centre cell for `r = 0`), clipped to the occupied box.
    fn ring(&self, centre: (i64, i64), r: i64, out: &mut Vec<usize>) {
        let (bx0, by0, bx1, by1) = self.bounds;
        let (cx, cy) = centre;
        let (x0, x1) = (cx.saturating_sub(r), cx.saturating_add(r));
        let (y0, y1) = (cy.saturating_sub(r), cy.saturating_add(r));
        let (ry0, ry1) = (y0.max(by0), y1.min(by1));
        if ry0 > ry1 {
            return;
        }
        for x in x0.max(bx0)..=x1.min(bx1) {
            if x == x0 || x == x1 {
                self.column(x, ry0, ry1, out);
            } else {
                if y0 >= by0 {
                    self.column(x, y0, y0, out);
                }
                if y1 <= by1 && y1 != y0 {
                    self.column(x, y1, y1, out);
                }
            }
        }
    }
}

/// Whether `dodgy_2d` would pick a random direction for this pair: the same test it makes, on
/// the same `f32` values (agent at the origin, neighbour at `rel`).
fn degenerate(rel: Vec2, own_velocity: Vec2, other: &Agent, radius: f32, step: f32) -> bool {
    let sum = radius + other.radius;
    if rel.length_squared() > sum * sum {
        return false;
    }
    let away = (own_velocity - other.velocity) - rel / step;
    let recip = away.length_recip();
    !(recip.is_finite() && recip > 0.0)
}

/// Unit direction fixed by the unordered pair `a`, `b`, pointing from the lower id to the
/// higher; golden-ratio spread so different pairs pick different directions.
pub(crate) fn pair_direction(a: AgentId, b: AgentId) -> C64 {
    let (lo, hi) = if a < b { (a.0, b.0) } else { (b.0, a.0) };
    let h = (u64::from(lo) << 32) | u64::from(hi);
    let frac = (h as f64 * 0.618_033_988_749_894_9).fract();
    C64::from_polar(1.0, std::f64::consts::TAU * frac)
}

impl Planner for OrcaPlanner {
    fn mode(&self) -> Mode {
        Mode::Orca
    }

    fn tick(&mut self, input: &PlanInput<'_>, out: &mut Plan) -> Result<(), PlanError> {
        validate(input)?;
        let elapsed = match self.last {
            Some(prev) if input.now >= prev => Some((input.now - prev).as_secs_f64()),
            _ => None,
        };
        let mut last = self.last;
        let dt = step_dt(&mut last, input.now, self.cfg.max_dt_s)?;
        self.last = last;
        out.now = input.now;
        out.setpoints.clear();
        out.diagnostics.mode = Mode::Orca;
        out.diagnostics.teams.clear();
        out.diagnostics.warnings.clear();

        let radius = self.agent_radius().max(0.0);
        let limit = self.cfg.speed_limit_mps.clamp(0.0, MAX_SPEED_MPS);
        let speed = self.cfg.speed_mps.clamp(0.0, limit);
        let step = if dt > 0.0 { dt } else { self.cfg.max_dt_s }.clamp(MIN_STEP_S, 1e3);
        let horizon = self.opts.time_horizon_s.clamp(MIN_STEP_S, 1e6);
        let reach = self.opts.neighbour_distance_m.max(0.0);
        let tol = self.opts.arrival_tolerance_m.max(0.0);

        // Cooperative bodies first (input order), then singular ones.
        let mut bodies: Vec<Body> = Vec::new();
        let mut goals: Vec<C64> = Vec::new();
        let mut altitudes: Vec<f64> = Vec::new();
        for team in input.teams {
            for a in team.agents {
                let prev = self
                    .coop
                    .binary_search_by_key(&a.id, |s| s.id)
                    .ok()
                    .and_then(|k| self.coop.get(k));
                bodies.push(Body {
                    id: a.id,
                    z: a.position.xy(),
                    velocity: prev.map_or(C64::new(0.0, 0.0), |p| p.velocity),
                    radius,
                    singular: false,
                });
                goals.push(a.goal.xy());
                altitudes.push(prev.map_or(a.position.z, |p| p.altitude));
            }
        }
        let n = bodies.len();
        bodies.extend(self.singular_bodies(input.singular, elapsed));
        // Teammates: rings of small cells searched outwards until nothing nearer than the
        // k-th found (or within reach) can remain. Singular agents: one 3 x 3 block of cells
        // as large as the reach.
        let coop_grid = Grid::new(
            bodies.get(..n).unwrap_or(&[]),
            0,
            (2.0 * radius).max(reach / 4.0).max(1e-3),
        );
        let max_singular = bodies.iter().skip(n).map(|b| b.radius).fold(0.0, f64::max);
        let singular_grid = Grid::new(
            bodies.get(n..).unwrap_or(&[]),
            n,
            (reach + radius + max_singular).max(1e-3),
        );
        let k_max = self.opts.max_neighbours;
        let coop_bodies = bodies.get(..n).unwrap_or(&[]);

        let options = AvoidanceOptions {
            obstacle_margin: 0.0,
            time_horizon: horizon as f32,
            obstacle_time_horizon: horizon as f32,
        };
        let mut near: Vec<usize> = Vec::new();
        let mut coop_near: Vec<(f64, usize)> = Vec::new();
        let mut chosen: Vec<usize> = Vec::new();
        let mut neighbours: Vec<Cow<'static, Agent>> = Vec::new();
        let mut velocities: Vec<C64> = Vec::with_capacity(n);
        let mut phases: Vec<Phase> = Vec::with_capacity(n);
        let warnings = &mut out.diagnostics.warnings;
        for (i, me) in bodies.iter().take(n).enumerate() {
            // Preferred velocity: to the goal, no overshoot within one step.
            let to_goal = goals.get(i).map_or(C64::new(0.0, 0.0), |g| g - me.z);
            let dist = to_goal.norm();
            let arrived = dist <= tol;
            let preferred = if arrived || !dist.is_finite() || dist == 0.0 {
                C64::new(0.0, 0.0)
            } else {
                to_goal * (speed.min(dist / step) / dist)
            };

            chosen.clear();
            let mut inside: Option<f64> = None;
            let (cx, cy) = Grid::key(singular_grid.cell, me.z);
            near.clear();
            for x in cx.saturating_sub(1)..=cx.saturating_add(1) {
                singular_grid.column(x, cy.saturating_sub(1), cy.saturating_add(1), &mut near);
            }
            for &j in &near {
                let Some(other) = bodies.get(j) else { continue };
                let d = (other.z - me.z).norm();
                let gap = d - me.radius - other.radius;
                if gap > reach || gap.is_nan() {
                    continue;
                }
                if d < other.radius {
                    let depth = other.radius - d;
                    inside = Some(inside.map_or(depth, |x: f64| x.max(depth)));
                }
                chosen.push(j);
            }
            coop_grid.nearest(coop_bodies, i, reach, k_max, &mut near, &mut coop_near);
            chosen.extend(coop_near.iter().map(|&(_, j)| j));
            // Singular agents first, then teammates by gap: a fixed order, so a fixed result.
            let own_velocity = to_vec2(me.velocity);
            neighbours.clear();
            for &j in &chosen {
                let Some(other) = bodies.get(j) else { continue };
                let mut agent = Agent {
                    position: to_vec2(other.z - me.z),
                    velocity: to_vec2(other.velocity),
                    radius: other.radius as f32,
                    avoidance_responsibility: if other.singular { 0.0 } else { 1.0 },
                };
                if !(agent.position.is_finite() && agent.velocity.is_finite()) {
                    continue;
                }
                let mut ok = true;
                for turn in 0..4 {
                    if !degenerate(
                        agent.position,
                        own_velocity,
                        &agent,
                        radius as f32,
                        step as f32,
                    ) {
                        ok = true;
                        break;
                    }
                    ok = false;
                    let sign = if me.id < other.id { 1.0 } else { -1.0 };
                    let quarter = C64::new(0.0, 1.0).powu(turn);
                    let shift =
                        pair_direction(me.id, other.id) * quarter * (sign * DEGENERATE_OFFSET_M);
                    agent.position = to_vec2(other.z - me.z + shift);
                }
                if ok {
                    neighbours.push(Cow::Owned(agent));
                }
            }
            let me_agent = Agent {
                position: Vec2::ZERO,
                velocity: own_velocity,
                radius: radius as f32,
                avoidance_responsibility: 1.0,
            };
            let solve = |preferred: C64| {
                let v = me_agent.compute_avoiding_velocity(
                    &neighbours,
                    &[],
                    to_vec2(preferred),
                    limit as f32,
                    step as f32,
                    &options,
                );
                C64::new(f64::from(v.x), f64::from(v.y))
            };
            let mut v = solve(preferred);
            let turn = self.opts.symmetry_break_rad;
            if turn != 0.0 && turn.is_finite() && !neighbours.is_empty() {
                let off = (v - preferred).norm();
                if off > 1e-6 + 1e-2 * preferred.norm() {
                    v = solve(preferred * C64::from_polar(1.0, -turn));
                }
            }
            if !(v.re.is_finite() && v.im.is_finite()) {
                v = C64::new(0.0, 0.0);
            }
            // f32 rounding may exceed the limit by an ulp; the limit is a hard contract.
            let s = v.norm();
            if s > limit {
                v *= limit / s * (1.0 - 1e-12);
            }
            velocities.push(v);
            phases.push(match inside {
                Some(depth) => {
                    warnings.push(Warning::InsideZone {
                        agent: me.id,
                        depth,
                    });
                    Phase::Escaping
                }
                None if arrived => Phase::Arrived,
                None => Phase::Approach,
            });
        }

        // Setpoints, team diagnostics, next tick's state.
        let mut k = 0usize;
        let mut next: Vec<CoopState> = Vec::with_capacity(n);
        for team in input.teams {
            let mut pull = C64::new(0.0, 0.0);
            for _ in team.agents {
                let (Some(b), Some(&v), Some(&phase), Some(&altitude), Some(&goal)) = (
                    bodies.get(k),
                    velocities.get(k),
                    phases.get(k),
                    altitudes.get(k),
                    goals.get(k),
                ) else {
                    break;
                };
                pull += goal - b.z;
                out.setpoints.push(Setpoint {
                    id: b.id,
                    team: team.id,
                    position: Point3::from_xy(b.z + v * dt, altitude),
                    velocity: Point3::from_xy(v, 0.0),
                    phase,
                });
                next.push(CoopState {
                    id: b.id,
                    velocity: v,
                    altitude,
                });
                k += 1;
            }
            out.diagnostics.teams.push(TeamDiagnostics {
                team: team.id,
                beta: !input.singular.is_empty(),
                theta_rad: if pull.norm_sqr() > 0.0 {
                    pull.arg()
                } else {
                    0.0
                },
                phi_rate: 0.0,
                bodies: input.singular.len(),
                replanned: true,
                certificate: None,
                newton_iterations: 0,
                newton_iterations_max: 0,
            });
        }
        separation_monitor(&out.setpoints, 2.0 * radius, warnings);
        next.sort_unstable_by_key(|s| s.id);
        self.coop = next;
        let mut singular: Vec<SingularState> = bodies
            .iter()
            .skip(n)
            .map(|b| SingularState {
                id: b.id,
                position: b.z,
                velocity: b.velocity,
            })
            .collect();
        singular.sort_unstable_by_key(|s| s.id);
        self.singular = singular;
        Ok(())
    }
}

/// Warn about every pair of planned positions closer than `required` (horizontal), by a
/// sort-and-sweep on x.
fn separation_monitor(setpoints: &[Setpoint], required: f64, warnings: &mut Vec<Warning>) {
    if required <= 0.0 {
        return;
    }
    let mut order: Vec<(f64, f64, AgentId)> = setpoints
        .iter()
        .map(|s| (s.position.x, s.position.y, s.id))
        .collect();
    order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.2.cmp(&b.2)));
    for (k, a) in order.iter().enumerate() {
        for b in order.iter().skip(k + 1) {
            if b.0 - a.0 >= required {
                break;
            }
            let distance = (b.0 - a.0).hypot(b.1 - a.1);
            if distance < required {
                let (a, b) = if a.2 < b.2 { (a.2, b.2) } else { (b.2, a.2) };
                warnings.push(Warning::Separation { a, b, distance });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::{TeamAgent, TeamId, TeamInput, test_agent as agent};
    use crate::sncf::SncfPlanner;
    use proptest::prelude::*;

    const TICK_MS: u64 = 10;

    fn singular(id: u32, x: f64, y: f64, radius: f64) -> SingularAgent {
        SingularAgent {
            id: AgentId(id),
            position: Point3::new(x, y, 1.0),
            radius,
            velocity: Point3::new(0.0, 0.0, 0.0),
        }
    }

    /// Fly `agents` with perfect tracking; `singular_at(k)` gives the singular agents of tick
    /// `k`. Returns every plan.
    fn run(
        planner: &mut OrcaPlanner,
        agents: &[TeamAgent],
        singular_at: impl Fn(usize) -> Vec<SingularAgent>,
        ticks: usize,
    ) -> Vec<Plan> {
        let mut team = agents.to_vec();
        let mut plans = Vec::with_capacity(ticks);
        let mut plan = Plan::new(planner.mode());
        for k in 0..ticks {
            let s = singular_at(k);
            let teams = [TeamInput {
                id: TeamId(1),
                agents: &team,
            }];
            let input = PlanInput {
                now: Timestamp::from_millis(TICK_MS * k as u64),
                teams: &teams,
                singular: &s,
            };
            planner.tick(&input, &mut plan).unwrap();
            for a in team.iter_mut() {
                a.position = plan.setpoint(a.id).unwrap().position;
            }
            plans.push(plan.clone());
        }
        plans
    }

    fn min_separation(plans: &[Plan]) -> f64 {
        let mut best = f64::INFINITY;
        for p in plans {
            for (i, a) in p.setpoints.iter().enumerate() {
                for b in &p.setpoints[i + 1..] {
                    best = best.min((a.position.xy() - b.position.xy()).norm());
                }
            }
        }
        best
    }

    fn all_arrived(plan: &Plan, agents: &[TeamAgent], tol: f64) -> bool {
        agents.iter().all(|a| {
            let s = plan.setpoint(a.id).unwrap();
            s.phase == Phase::Arrived && (s.position.xy() - a.goal.xy()).norm() <= tol
        })
    }

    #[test]
    fn same_input_runs_through_flow_and_orca() {
        let agents = [
            agent(1, -2.0, 0.3, 3.0, 0.3),
            agent(2, -2.0, -0.3, 3.0, -0.3),
        ];
        let failed = [singular(9, 0.0, 0.0, 0.4)];
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &agents,
        }];
        let mut planners: Vec<Box<dyn Planner>> = vec![
            Box::new(SncfPlanner::new(FlowConfig::default(), 0.0)),
            Box::new(OrcaPlanner::new(
                FlowConfig::default(),
                OrcaOptions::default(),
            )),
        ];
        for p in planners.iter_mut() {
            let mut plan = Plan::new(p.mode());
            for k in 0..3u64 {
                let input = PlanInput {
                    now: Timestamp::from_millis(TICK_MS * k),
                    teams: &teams,
                    singular: &failed,
                };
                p.tick(&input, &mut plan).unwrap();
            }
            assert_eq!(plan.diagnostics.mode, p.mode());
            let ids: Vec<AgentId> = plan.setpoints.iter().map(|s| s.id).collect();
            assert_eq!(ids, vec![AgentId(1), AgentId(2)]);
            assert_eq!(plan.diagnostics.teams.len(), 1);
            // Both head downstream (+x) at no more than the limit.
            for s in &plan.setpoints {
                assert!(s.velocity.x > 0.0, "{:?}: {s:?}", p.mode());
                assert!(s.velocity.xy().norm() <= 0.5 + 1e-9);
            }
        }
        assert_eq!(planners[1].mode(), Mode::Orca);
    }

    #[test]
    fn head_on_swap_keeps_discs_apart_and_arrives() {
        let mut p = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
        let agents = [agent(1, -2.0, 0.0, 2.0, 0.0), agent(2, 2.0, 0.0, -2.0, 0.0)];
        let plans = run(&mut p, &agents, |_| Vec::new(), 3000);
        let d = min_separation(&plans);
        let need = 2.0 * p.agent_radius();
        assert!(d >= need - 1e-3, "min separation {d} < {need}");
        assert!(d < need + 0.05, "they did pass close: {d}");
        assert!(all_arrived(plans.last().unwrap(), &agents, 0.01));
    }

    #[test]
    fn plain_orca_deadlocks_head_on() {
        // Why `symmetry_break_rad` exists: without it the pair stops nose to nose.
        let opts = OrcaOptions {
            symmetry_break_rad: 0.0,
            ..OrcaOptions::default()
        };
        let mut p = OrcaPlanner::new(FlowConfig::default(), opts);
        let agents = [agent(1, -2.0, 0.0, 2.0, 0.0), agent(2, 2.0, 0.0, -2.0, 0.0)];
        let plans = run(&mut p, &agents, |_| Vec::new(), 3000);
        let last = plans.last().unwrap();
        assert!(!all_arrived(last, &agents, 0.01));
        for s in &last.setpoints {
            assert!(s.position.y == 0.0 && s.position.x.abs() < 0.11, "{s:?}");
        }
    }

    #[test]
    fn crossing_streams_keep_discs_apart_and_arrive() {
        let mut p = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
        let mut agents = Vec::new();
        for k in 0..4 {
            let o = 0.3 * k as f64 - 0.45;
            // Eastbound and northbound rows meeting at the origin.
            agents.push(agent(k, -2.5, o, 2.5, o));
            agents.push(agent(10 + k, o, -2.5, o, 2.5));
        }
        let plans = run(&mut p, &agents, |_| Vec::new(), 6000);
        let d = min_separation(&plans);
        let need = 2.0 * p.agent_radius();
        assert!(d >= need - 1e-3, "min separation {d} < {need}");
        assert!(all_arrived(plans.last().unwrap(), &agents, 0.01));
        // The run-time monitor agrees with the measured separation.
        let warned = plans.iter().any(|pl| {
            pl.diagnostics
                .warnings
                .iter()
                .any(|w| matches!(w, Warning::Separation { .. }))
        });
        assert_eq!(warned, d < need, "{d}");
    }

    #[test]
    fn avoids_a_static_singular_agent() {
        let mut p = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
        // Straight at it, on the line through its centre.
        let agents = [agent(1, -2.0, 0.0, 2.0, 0.0), agent(2, -2.0, 0.6, 2.0, 0.6)];
        let plans = run(&mut p, &agents, |_| vec![singular(9, 0.0, 0.0, 0.4)], 3000);
        let need = 0.4 + p.agent_radius();
        let closest = plans
            .iter()
            .flat_map(|pl| pl.setpoints.iter())
            .map(|s| s.position.xy().norm())
            .fold(f64::INFINITY, f64::min);
        assert!(closest >= need - 1e-3, "{closest} < {need}");
        assert!(all_arrived(plans.last().unwrap(), &agents, 0.01));
        assert!(min_separation(&plans) >= 2.0 * p.agent_radius() - 1e-3);
    }

    #[test]
    fn estimated_velocity_dodges_a_moving_singular_agent() {
        // A non-cooperative agent flies at 0.3 m/s straight through a hovering agent.
        let hover = [agent(1, 0.0, 0.0, 0.0, 0.0)];
        let intruder = |k: usize| {
            let t = (TICK_MS * k as u64) as f64 * 1e-3;
            vec![singular(9, -3.0 + 0.3 * t, 0.0, 0.2)]
        };
        // Closest approach (a setpoint is for the next tick) and the intruder's distance when
        // the hovering agent first moves.
        let fly = |motion| {
            let opts = OrcaOptions {
                singular_motion: motion,
                ..OrcaOptions::default()
            };
            let mut p = OrcaPlanner::new(FlowConfig::default(), opts);
            let plans = run(&mut p, &hover, intruder, 2000);
            let v = p.singular_velocity(AgentId(9)).unwrap();
            let gap = |k: usize| {
                (plans[k].setpoints[0].position.xy() - intruder(k + 1)[0].position.xy()).norm()
            };
            let closest = (0..plans.len()).map(gap).fold(f64::INFINITY, f64::min);
            let first = plans
                .iter()
                .position(|pl| pl.setpoints[0].velocity.xy().norm() > 1e-3)
                .unwrap();
            let reacted_at =
                (plans[first].setpoints[0].position.xy() - intruder(first)[0].position.xy()).norm();
            (closest, reacted_at, v)
        };
        let need = 0.2 + 0.1;
        let (closest_est, reacted_at, v) = fly(SingularMotion::Estimated);
        let closest = closest_est;
        assert!((v.x - 0.3).abs() < 1e-6 && v.y.abs() < 1e-9, "{v:?}");
        assert!(closest >= need - 1e-3, "estimated: {closest}");
        // Time to contact equals the 2 s horizon: (0.9 - 0.3) m at 0.3 m/s.
        assert!((reacted_at - 0.9).abs() < 0.02, "{reacted_at}");
        let (closest, reacted_at, v) = fly(SingularMotion::Static);
        assert_eq!(v, Point3::default());
        // Believing it static, the agent lags one intruder step (0.3 m/s * 10 ms) behind.
        assert!(closest < closest_est, "{closest} vs {closest_est}");
        assert!(closest >= need - 0.003 - 1e-4, "static: {closest}");
        assert!(
            reacted_at < need + 0.01,
            "static reacts only on contact: {reacted_at}"
        );
    }

    #[test]
    fn agent_inside_a_zone_escapes() {
        let mut p = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
        let agents = [agent(1, 0.1, 0.05, 0.1, 0.05)];
        let plans = run(&mut p, &agents, |_| vec![singular(9, 0.0, 0.0, 0.4)], 500);
        assert_eq!(plans[0].setpoints[0].phase, Phase::Escaping);
        assert!(plans[0].diagnostics.warnings.iter().any(|w| matches!(
            w,
            Warning::InsideZone { agent: AgentId(1), depth } if (*depth - (0.4 - 0.1f64.hypot(0.05))).abs() < 1e-12
        )));
        let last = plans.last().unwrap().setpoints[0];
        assert!(last.position.xy().norm() >= 0.4, "{last:?}");
        assert_ne!(last.phase, Phase::Escaping);
    }

    #[test]
    fn coincident_agents_separate_deterministically() {
        let agents = [agent(1, 0.0, 0.0, 0.0, 0.0), agent(2, 0.0, 0.0, 0.0, 0.0)];
        let a = run(
            &mut OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default()),
            &agents,
            |_| Vec::new(),
            300,
        );
        let b = run(
            &mut OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default()),
            &agents,
            |_| Vec::new(),
            300,
        );
        assert!(same_bits(&a, &b));
        let last = a.last().unwrap();
        let d = (last.setpoints[0].position.xy() - last.setpoints[1].position.xy()).norm();
        assert!(d >= 2.0 * 0.1 - 1e-3, "{d}");
        // They moved apart in opposite directions.
        let v0 = a[1].setpoints[0].velocity.xy();
        let v1 = a[1].setpoints[1].velocity.xy();
        assert!(v0.norm() > 0.0 && (v0 + v1).norm() < 1e-6, "{v0} {v1}");
    }

    fn same_bits(a: &[Plan], b: &[Plan]) -> bool {
        let bits = |p: &Point3| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
        a.len() == b.len()
            && a.iter().zip(b).all(|(x, y)| {
                x.diagnostics == y.diagnostics
                    && x.setpoints.len() == y.setpoints.len()
                    && x.setpoints.iter().zip(&y.setpoints).all(|(s, t)| {
                        s.id == t.id
                            && s.phase == t.phase
                            && bits(&s.position) == bits(&t.position)
                            && bits(&s.velocity) == bits(&t.velocity)
                    })
            })
    }

    #[test]
    fn deterministic_bit_for_bit() {
        let mut agents = Vec::new();
        for k in 0..12u32 {
            let a = std::f64::consts::TAU * f64::from(k) / 12.0;
            let (s, c) = a.sin_cos();
            agents.push(agent(k, 2.0 * c, 2.0 * s, -2.0 * c, -2.0 * s));
        }
        let s = |_| vec![singular(99, 0.05, -0.02, 0.3)];
        let a = run(
            &mut OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default()),
            &agents,
            s,
            800,
        );
        let b = run(
            &mut OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default()),
            &agents,
            s,
            800,
        );
        assert!(same_bits(&a, &b));
        // And the run did something: every agent left its start.
        let last = a.last().unwrap();
        for (s, start) in last.setpoints.iter().zip(&agents) {
            assert!(
                (s.position.xy() - start.position.xy()).norm() > 0.5,
                "{s:?}"
            );
        }
    }

    #[test]
    fn first_tick_holds_position_and_speed_is_limited() {
        let mut p = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
        let agents = [agent(1, 0.0, 0.0, 10.0, 0.0)];
        let plans = run(&mut p, &agents, |_| Vec::new(), 50);
        assert_eq!(plans[0].setpoints[0].position, agents[0].position);
        for pl in &plans {
            let v = pl.setpoints[0].velocity;
            assert!((v.xy().norm() - 0.3).abs() < 1e-6, "nominal speed: {v:?}");
            assert_eq!(v.z, 0.0);
        }
        // desired = position + v dt
        let (a, b) = (&plans[10].setpoints[0], &plans[11].setpoints[0]);
        assert_eq!(b.position.xy(), a.position.xy() + b.velocity.xy() * 0.01);
    }

    #[test]
    fn ring_search_finds_the_k_nearest() {
        // Clustered and spread points, a few exact ties, compared with a full scan.
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut bodies: Vec<Body> = (0..400)
            .map(|k| {
                let spread = if k % 3 == 0 { 20.0 } else { 3.0 };
                Body {
                    id: AgentId(k),
                    z: C64::new(spread * (next() - 0.5), spread * (next() - 0.5)),
                    velocity: C64::new(0.0, 0.0),
                    radius: 0.1,
                    singular: false,
                }
            })
            .collect();
        for k in 0..20 {
            bodies[k + 1].z = bodies[0].z + C64::new(0.3, 0.0) * C64::from_polar(1.0, k as f64);
        }
        for &(cell, reach, k) in &[
            (0.5, 2.0, 10usize),
            (0.2, 0.5, 3),
            (1.0, 20.0, 50),
            (0.5, f64::INFINITY, 7),
            (0.5, 2.0, 0),
        ] {
            let grid = Grid::new(&bodies, 0, cell);
            let (mut scratch, mut got) = (Vec::new(), Vec::new());
            for i in 0..bodies.len() {
                grid.nearest(&bodies, i, reach, k, &mut scratch, &mut got);
                let mut all: Vec<(f64, usize)> = (0..bodies.len())
                    .filter(|&j| j != i)
                    .map(|j| ((bodies[j].z - bodies[i].z).norm() - 0.1 - 0.1, j))
                    .filter(|&(g, _)| g <= reach)
                    .collect();
                all.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                all.truncate(k);
                assert_eq!(got, all, "cell {cell} reach {reach} k {k} agent {i}");
            }
        }
    }

    #[test]
    fn extreme_coordinates_stay_finite() {
        let big = 1e300;
        let agents = [
            agent(1, big, -big, -big, big),
            agent(2, -big, big, big, -big),
            // Overlapping discs hovering 1e7 m out, where an f32 step is a whole metre.
            agent(3, 1e7, 1e7, 1e7, 1e7),
            agent(4, 1e7 + 0.15, 1e7, 1e7 + 0.15, 1e7),
        ];
        let far = |k: usize| vec![singular(9, big * (k as f64 + 1.0) * 1e-8, 0.0, 1e-9)];
        let mut p = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
        let plans = run(&mut p, &agents, far, 200);
        for pl in &plans {
            for s in &pl.setpoints {
                assert!(s.position.is_finite() && s.velocity.is_finite(), "{s:?}");
            }
        }
        // Resolved in the agents' own frame, not lost to f32: pushed apart to 2 (mu + eta).
        let last = plans.last().unwrap();
        let d = (last.setpoints[2].position.xy() - last.setpoints[3].position.xy()).norm();
        assert!((d - 0.2).abs() < 1e-3, "{d}");
        assert!(p.singular_velocity(AgentId(9)).unwrap().x <= MAX_SINGULAR_SPEED_MPS);
    }

    #[test]
    fn rejects_what_the_flow_planners_reject() {
        let mut p = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
        let mut plan = Plan::new(p.mode());
        let agents = [agent(1, 0.0, 0.0, 1.0, 0.0)];
        let dup = [singular(1, 1.0, 1.0, 0.4)];
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &agents,
        }];
        let input = |now, singular| PlanInput {
            now: Timestamp::from_millis(now),
            teams: &teams,
            singular,
        };
        assert_eq!(
            p.tick(&input(0, &dup), &mut plan),
            Err(PlanError::DuplicateAgent(AgentId(1)))
        );
        p.tick(&input(20, &[]), &mut plan).unwrap();
        assert!(matches!(
            p.tick(&input(10, &[]), &mut plan),
            Err(PlanError::TimeWentBackwards { .. })
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        #[test]
        fn random_scenes_never_panic(
            coop in prop::collection::vec(
                ((-1e3f64..1e3, -1e3f64..1e3), (-1e3f64..1e3, -1e3f64..1e3)), 0..12),
            sing in prop::collection::vec(((-1e3f64..1e3, -1e3f64..1e3), 1e-6f64..5.0), 0..6),
            steps in prop::collection::vec(0u64..300, 1..6),
            clump in any::<bool>(),
        ) {
            let scale = if clump { 1e-3 } else { 1.0 };
            let agents: Vec<TeamAgent> = coop
                .iter()
                .enumerate()
                .map(|(k, ((x, y), (gx, gy)))| agent(k as u32, x * scale, y * scale, *gx, *gy))
                .collect();
            let singular: Vec<SingularAgent> = sing
                .iter()
                .enumerate()
                .map(|(k, ((x, y), r))| self::singular(1000 + k as u32, x * scale, y * scale, *r))
                .collect();
            let teams = [TeamInput { id: TeamId(1), agents: &agents }];
            let mut p = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
            let mut q = p.clone();
            let mut plan = Plan::new(p.mode());
            let mut other = Plan::new(q.mode());
            let mut now = 0u64;
            for s in steps {
                now += s;
                let input = PlanInput { now: Timestamp::from_millis(now), teams: &teams, singular: &singular };
                p.tick(&input, &mut plan).unwrap();
                q.tick(&input, &mut other).unwrap();
                prop_assert_eq!(plan.setpoints.len(), agents.len());
                for sp in &plan.setpoints {
                    prop_assert!(sp.position.is_finite() && sp.velocity.is_finite());
                    prop_assert!(sp.velocity.xy().norm() <= 0.5);
                }
                prop_assert!(same_bits(std::slice::from_ref(&plan), std::slice::from_ref(&other)));
            }
        }
    }
}
