//! Separation layer: the smallest change to the planner's velocities that keeps every pair of
//! airborne agents, and every agent and the geofence, apart (issue 11, section 1).
//!
//! It sits under any planner (flow or ORCA). Each tick it takes every airborne agent's measured
//! horizontal position and a velocity: for a cooperative agent the planner's nominal one, for
//! an uncontrolled one (failed, non-cooperative) the measured one. It returns, for each
//! cooperative agent, the velocity closest to the nominal one (least squares, summed over the
//! agents) that keeps the barrier conditions below; uncontrolled agents are obstacles that
//! move with their measured velocity and do not yield.
//!
//! # Barrier conditions
//!
//! For a pair at centres `p_i`, `p_j` (horizontal, world frame) with `p = p_i - p_j` and
//! `h = |p|^2 - d^2`, `d` = [`SafetyOptions::separation_m`] (`2 (eta + mu)`), the layer asks
//! `dh/dt >= -gamma h`, the barrier certificates of Wang, Ames and Egerstedt ("Safety barrier
//! certificates for collisions-free multirobot systems", 2017) that the Robotarium wraps
//! around every user's controller:
//!
//! - two cooperative agents: `2 p . (v_i - v_j) >= -gamma h` (both may yield);
//! - a cooperative agent and an uncontrolled one moving at `w`: `2 p . (v_i - w) >= -gamma h`;
//! - the geofence `[x_min, x_max] x [y_min, y_max]`: for each wall `h = ` distance of the
//!   centre to the wall and `dh/dt >= -gamma h` (for example `-v_x <= gamma (x - x_min)`);
//! - the speed limit: `|v_i| <= v_max` (a second-order cone).
//!
//! Each pair condition is divided by `2 |p|` (unit normal) before it is handed to the solver.
//!
//! # Why pairs stay apart
//!
//! The station applies a velocity for one tick `dt`. If both agents of a pair move at their
//! layer velocities for `dt`, then `h` after the tick is
//! `|p + dt v|^2 - d^2 = h + 2 dt p . v + dt^2 |v|^2 >= h (1 - gamma dt)`, with `v` the relative
//! velocity. So with `gamma dt <= 1` a pair that starts at least `d` apart stays at least `d`
//! apart, tick after tick, exactly and not only in the continuous-time limit; a pair closer
//! than `d` (after a failure beside it, say) is driven apart, `h` growing towards zero at
//! rate `gamma`. The same holds for each wall. The assumptions: each agent moves at its
//! commanded velocity over the tick (deviations are what `eta` in `d = 2 (eta + mu)` pays for),
//! the positions are current (latency adds `v * latency` of error, also inside `eta`), an
//! uncontrolled agent keeps its measured velocity over the tick, and the conditions are
//! feasible together with the speed limit (below).
//!
//! # The reference filter
//!
//! The station flies an acceleration-limited reference ([`crate::shaping`]); a velocity the
//! filter could not reach in one tick would break the feed-forward. With
//! [`SafetyOptions::max_acceleration_mps2`] the result also stays within `a dt` of each
//! agent's current reference velocity (another cone). The barrier then has to be kept with
//! bounded braking: the allowed closing speed `gamma h / (2 |p|)` falls at about `gamma` times
//! the closing speed, so two agents closing at `v` each need about `gamma v` of deceleration
//! each; with `gamma = 2 /s`, 0.8 m/s and 1.8 m/s² that fits. An uncontrolled agent closing
//! fast can ask for more, and that is reported as infeasible.
//!
//! # Infeasibility
//!
//! Squeezed agents (three on a line closing in, an uncontrolled agent faster than the speed
//! limit lets anyone evade) can make the conditions contradict the speed limit. Every pair,
//! intruder and wall condition carries a slack variable with an exact (L1) penalty
//! [`SafetyOptions::slack_weight`], so the problem always has a solution: where the
//! conditions can all be kept, the slack is zero and the solution is the exact least-squares
//! one; where they cannot, the layer brakes along the constraint normals as far as the speed
//! limit allows, keeps the violation as small as the penalty makes it, and reports the agents
//! concerned as [`Adjustment::Infeasible`]. If the solver itself fails (it has not, in the
//! property test), the agents of that group hold (zero velocity) and are reported infeasible.
//! Where an infeasible agent goes next (hold, climb to another layer) is the caller's choice.
//!
//! # Cost
//!
//! A condition can only bind for pairs closer than `r = (s + sqrt(s^2 + gamma^2 d^2)) / gamma`,
//! `s` the largest closing speed (twice the speed limit for two cooperative agents): further
//! apart, `gamma h / (2 |p|) >= s` whatever the velocities. Only such pairs are candidates
//! (a grid of cells of size `r`), and only the conditions the current velocities break enter
//! the problem: the layer starts from the nominal velocities, solves the groups of agents
//! linked by broken conditions, checks every candidate against the result, adds what is now
//! broken, and solves again (at most [`MAX_ROUNDS`] times). Agents whose nominal velocities
//! break nothing are returned unchanged, to the bit, and cost only the candidate checks.
//!
//! The solver is Clarabel (interior point, sparse). It keeps timers of its own but nothing it
//! returns depends on them (no time limit is set), so the layer is deterministic: the same
//! bodies give the same velocities.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

use crate::field::C64;
use crate::geom::Point3;
use crate::orca::{Grid, pair_direction};
use crate::planner::AgentId;

/// Most solve-and-check rounds per tick; what is still broken after them is reported.
pub const MAX_ROUNDS: usize = 8;

/// Slack above which a condition counts as not kept, m/s (conditions are normalised).
const SLACK_TOL: f64 = 1e-6;

/// How much a condition may be broken before it is added to the problem, m/s: the solver's
/// own accuracy, so that a kept condition is not added again.
const BREAK_TOL: f64 = 1e-7;

/// Smallest centre distance used for a pair's normal, metres: two agents at one point still
/// get a direction (fixed by their ids) and a finite condition.
const MIN_DISTANCE_M: f64 = 1e-3;

/// Settings of the separation layer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyOptions {
    /// Smallest horizontal distance between the centres of two airborne agents, metres:
    /// `2 (eta + mu)`.
    pub separation_m: f64,
    /// Barrier gain `gamma`, 1/s: how fast a pair may close in on its limit (`h` decays at
    /// most as `exp(-gamma t)`). Keep `gamma * dt <= 1` for the tick `dt`.
    pub gamma_per_s: f64,
    /// Largest horizontal speed of a cooperative agent, m/s.
    pub speed_limit_mps: f64,
    /// Horizontal geofence `[x_min, y_min, x_max, y_max]`, metres, world frame: centres stay
    /// inside. `None`: no walls.
    pub fence_m: Option<[f64; 4]>,
    /// Largest change of a cooperative agent's velocity per second, m/s² (the reference
    /// filter's acceleration limit): the result stays within `a dt` of
    /// [`SafetyBody::current_velocity`]. `None`: no limit. Braking within the limit is not
    /// always enough; what cannot be kept is then reported (see the module docs).
    pub max_acceleration_mps2: Option<f64>,
    /// Penalty per m/s of a broken condition in the objective (`1/2 |v - u|^2` is in
    /// (m/s)^2): large enough that the slack is zero whenever the conditions can be kept.
    pub slack_weight: f64,
}

impl Default for SafetyOptions {
    /// `d = 0.24 m` (`2 (0.05 + 0.07)`), `gamma = 2 /s`, speed limit 0.8 m/s, no fence, no
    /// acceleration limit, slack weight 1000.
    fn default() -> Self {
        SafetyOptions {
            separation_m: 0.24,
            gamma_per_s: 2.0,
            speed_limit_mps: 0.8,
            fence_m: None,
            max_acceleration_mps2: None,
            slack_weight: 1e3,
        }
    }
}

/// Who an agent is to the layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyKind {
    /// Flies the planner's velocity, which the layer may change.
    Cooperative,
    /// Failed or non-cooperative: moves with its measured velocity and does not yield.
    Uncontrolled,
}

/// One airborne agent as the layer sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyBody {
    /// The agent.
    pub id: AgentId,
    /// Measured position, metres, world frame (only x and y are used).
    pub position: Point3,
    /// Cooperative: the planner's nominal velocity; uncontrolled: the measured one. m/s,
    /// world frame; z is passed through unchanged.
    pub velocity: Point3,
    /// Cooperative: the velocity it flies now (its reference's, before this tick), m/s,
    /// world frame; bounds the change when [`SafetyOptions::max_acceleration_mps2`] is set.
    /// Unused for uncontrolled agents.
    pub current_velocity: Point3,
    /// Uncontrolled: the distance, metres, every cooperative agent's centre keeps from its
    /// centre (an exclusion zone, say), at least [`SafetyOptions::separation_m`]; `None`:
    /// that separation. Unused for cooperative agents.
    pub separation_m: Option<f64>,
    /// Whether the layer may change its velocity.
    pub kind: BodyKind,
}

/// What the layer did to one cooperative agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Adjustment {
    /// The nominal velocity kept every condition and is returned as it was.
    Unchanged,
    /// Changed to keep the conditions.
    Adjusted,
    /// Not every condition involving it could be kept (see the module docs).
    Infeasible,
}

/// The layer's velocity for one cooperative agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeVelocity {
    /// The agent.
    pub id: AgentId,
    /// Velocity to fly, m/s, world frame (z as given).
    pub velocity: Point3,
    /// Horizontal change from the nominal velocity, m/s.
    pub change_mps: f64,
    /// What happened.
    pub adjustment: Adjustment,
}

/// What one call did, for the records.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LayerStats {
    /// Cooperative agents whose velocity changed (infeasible ones included).
    pub adjusted: usize,
    /// Cooperative agents with a condition not kept.
    pub infeasible: usize,
    /// Largest horizontal change of a velocity, m/s.
    pub largest_change_mps: f64,
    /// Conditions that entered a problem.
    pub active_conditions: usize,
    /// Problems solved (one per group of linked agents per round).
    pub solves: usize,
    /// Candidate conditions checked (pairs that could bind, walls close enough).
    pub candidates: usize,
}

/// Input the layer refuses.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SafetyError {
    /// A position or velocity is NaN or infinite.
    #[error("agent {0:?}: position or velocity is not finite")]
    NotFinite(AgentId),
    /// The options make no sense.
    #[error("separation layer options: {0}")]
    Options(&'static str),
}

/// One condition `a_i . v_i + a_j . v_j <= b` (unit normal).
#[derive(Debug, Clone, Copy)]
struct Condition {
    /// Cooperative agent (index among the cooperative ones).
    i: usize,
    /// Its coefficients.
    a_i: C64,
    /// The other cooperative agent and its coefficients, for a pair of cooperative agents.
    j: Option<(usize, C64)>,
    b: f64,
}

impl Condition {
    fn excess(&self, v: &[C64]) -> f64 {
        let mut lhs = dot(self.a_i, v[self.i]);
        if let Some((j, a_j)) = self.j {
            lhs += dot(a_j, v[j]);
        }
        lhs - self.b
    }
}

fn dot(a: C64, b: C64) -> f64 {
    a.re * b.re + a.im * b.im
}

/// The separation layer; see the module docs.
#[derive(Debug, Clone)]
pub struct SafetyLayer {
    opts: SafetyOptions,
}

impl SafetyLayer {
    /// A layer with `options`, checked.
    pub fn new(options: SafetyOptions) -> Result<Self, SafetyError> {
        let o = &options;
        if !(o.separation_m.is_finite() && o.separation_m > 0.0) {
            return Err(SafetyError::Options("separation_m must be positive"));
        }
        if !(o.gamma_per_s.is_finite() && o.gamma_per_s > 0.0) {
            return Err(SafetyError::Options("gamma_per_s must be positive"));
        }
        if !(o.speed_limit_mps.is_finite() && o.speed_limit_mps > 0.0) {
            return Err(SafetyError::Options("speed_limit_mps must be positive"));
        }
        if !(o.slack_weight.is_finite() && o.slack_weight > 0.0) {
            return Err(SafetyError::Options("slack_weight must be positive"));
        }
        if o.max_acceleration_mps2
            .is_some_and(|a| !(a.is_finite() && a > 0.0))
        {
            return Err(SafetyError::Options(
                "max_acceleration_mps2 must be positive",
            ));
        }
        if let Some(f) = o.fence_m
            && !(f.iter().all(|c| c.is_finite()) && f[0] < f[2] && f[1] < f[3])
        {
            return Err(SafetyError::Options(
                "fence_m must be [x_min, y_min, x_max, y_max]",
            ));
        }
        Ok(SafetyLayer { opts: options })
    }

    /// The options.
    pub fn options(&self) -> &SafetyOptions {
        &self.opts
    }

    /// Distance beyond which no condition between two cooperative bodies closing at `speed`
    /// m/s can bind, metres.
    pub fn reach_m(&self, speed: f64) -> f64 {
        reach(self.opts.gamma_per_s, self.opts.separation_m, speed)
    }

    /// The layer's velocities for the cooperative `bodies`, in their order, into `out`, for a
    /// tick of `dt_s` seconds (used only by the acceleration limit).
    pub fn filter(
        &mut self,
        bodies: &[SafetyBody],
        dt_s: f64,
        out: &mut Vec<SafeVelocity>,
    ) -> Result<LayerStats, SafetyError> {
        out.clear();
        for b in bodies {
            let current = b.kind == BodyKind::Uncontrolled || b.current_velocity.is_finite();
            let sep = b.separation_m.is_none_or(f64::is_finite);
            if !(b.position.is_finite() && b.velocity.is_finite() && current && sep) {
                return Err(SafetyError::NotFinite(b.id));
            }
        }
        // Velocity change allowed this tick, m/s.
        let max_dv = match self.opts.max_acceleration_mps2 {
            Some(a) if dt_s.is_finite() && dt_s > 0.0 => Some(a * dt_s),
            Some(_) => Some(0.0),
            None => None,
        };
        let o = self.opts;
        let vmax = o.speed_limit_mps;
        let coop: Vec<&SafetyBody> = bodies
            .iter()
            .filter(|b| b.kind == BodyKind::Cooperative)
            .collect();
        let other: Vec<&SafetyBody> = bodies
            .iter()
            .filter(|b| b.kind == BodyKind::Uncontrolled)
            .collect();
        let n = coop.len();
        let nominal: Vec<C64> = coop.iter().map(|b| b.velocity.xy()).collect();
        let current: Vec<C64> = coop.iter().map(|b| b.current_velocity.xy()).collect();
        let cands = self.candidates(&coop, &other);
        let mut stats = LayerStats {
            candidates: cands.len(),
            ..LayerStats::default()
        };

        let mut v = nominal.clone();
        // Over the speed limit: scaled down first (the cone would do the same alone).
        for z in &mut v {
            let s = z.norm();
            if s > vmax {
                *z *= vmax / s;
            }
        }
        let mut active: Vec<bool> = cands.iter().map(|c| c.excess(&v) > BREAK_TOL).collect();
        // Slack of each condition in its group's last solve; agents whose last solve failed.
        let mut slack = vec![0.0; cands.len()];
        let mut held = vec![false; n];
        for _ in 0..MAX_ROUNDS {
            if !active.iter().any(|&a| a) {
                break;
            }
            // One problem for every group at once (it separates; one set-up is cheaper than
            // many); if the solver fails on it, each group alone, so one bad group holds
            // only its own agents.
            let all = all_active(n, &cands, &active);
            stats.solves += 1;
            let together = self.solve(&all.0, &all.1, &cands, &nominal, &current, max_dv);
            let parts = match together {
                Some(solved) => vec![(all, Some(solved))],
                None => groups(n, &cands, &active)
                    .into_iter()
                    .map(|g| {
                        stats.solves += 1;
                        let solved = self.solve(&g.0, &g.1, &cands, &nominal, &current, max_dv);
                        (g, solved)
                    })
                    .collect(),
            };
            for ((members, conds), solved) in parts {
                match solved {
                    Some((vel, s)) => {
                        for (k, &m) in members.iter().enumerate() {
                            v[m] = vel[k];
                            held[m] = false;
                        }
                        for (k, &c) in conds.iter().enumerate() {
                            slack[c] = s[k];
                        }
                    }
                    None => {
                        for &m in &members {
                            v[m] = C64::new(0.0, 0.0);
                            held[m] = true;
                        }
                    }
                }
            }
            let mut added = false;
            for (k, c) in cands.iter().enumerate() {
                if !active[k] && c.excess(&v) > BREAK_TOL {
                    active[k] = true;
                    added = true;
                }
            }
            if !added {
                break;
            }
        }
        stats.active_conditions = active.iter().filter(|&&a| a).count();
        // Not kept: a slack left in the last solve, or still broken when the rounds ran out.
        let mut infeasible = held;
        for (k, c) in cands.iter().enumerate() {
            let broken = if active[k] {
                slack[k] > SLACK_TOL
            } else {
                c.excess(&v) > SLACK_TOL
            };
            if broken {
                infeasible[c.i] = true;
                if let Some((j, _)) = c.j {
                    infeasible[j] = true;
                }
            }
        }
        for (k, b) in coop.iter().enumerate() {
            let change = (v[k] - nominal[k]).norm();
            let adjustment = if infeasible[k] {
                Adjustment::Infeasible
            } else if v[k] == nominal[k] {
                Adjustment::Unchanged
            } else {
                Adjustment::Adjusted
            };
            if adjustment != Adjustment::Unchanged {
                stats.adjusted += 1;
            }
            if adjustment == Adjustment::Infeasible {
                stats.infeasible += 1;
            }
            stats.largest_change_mps = stats.largest_change_mps.max(change);
            out.push(SafeVelocity {
                id: b.id,
                velocity: if adjustment == Adjustment::Unchanged {
                    b.velocity
                } else {
                    Point3::from_xy(v[k], b.velocity.z)
                },
                change_mps: change,
                adjustment,
            });
        }
        Ok(stats)
    }

    /// Every condition that can bind: pairs closer than the reach, walls closer than
    /// `v_max / gamma`.
    fn candidates(&self, coop: &[&SafetyBody], other: &[&SafetyBody]) -> Vec<Condition> {
        let o = self.opts;
        let (g, d, vmax) = (o.gamma_per_s, o.separation_m, o.speed_limit_mps);
        let mut out = Vec::new();
        let z: Vec<C64> = coop.iter().map(|b| b.position.xy()).collect();
        // Unit normal from j to i, and gamma h / (2 |p|).
        let pair = |pi: C64, pj: C64, ids: (AgentId, AgentId), d: f64| -> (C64, f64) {
            let p = pi - pj;
            let dist = p.norm();
            let (unit, dist) = if dist >= MIN_DISTANCE_M {
                (p / dist, dist)
            } else {
                // pair_direction points from the lower id to the higher.
                let dir = pair_direction(ids.0, ids.1);
                (if ids.0 > ids.1 { dir } else { -dir }, MIN_DISTANCE_M)
            };
            let h = dist * dist - d * d;
            (unit, g * h / (2.0 * dist))
        };
        // Cooperative pairs.
        let coop_reach = self.reach_m(2.0 * vmax);
        let grid = Grid::over(z.iter().copied(), 0, coop_reach);
        let mut near = Vec::new();
        for (i, &zi) in z.iter().enumerate() {
            let (cx, cy) = Grid::key(grid.cell, zi);
            near.clear();
            for x in cx.saturating_sub(1)..=cx.saturating_add(1) {
                grid.column(x, cy.saturating_sub(1), cy.saturating_add(1), &mut near);
            }
            near.sort_unstable();
            for &j in near.iter().filter(|&&j| j > i) {
                if (z[j] - zi).norm() >= coop_reach {
                    continue;
                }
                // -p^ . v_i + p^ . v_j <= gamma h / (2 |p|)
                let (unit, b) = pair(zi, z[j], (coop[i].id, coop[j].id), d);
                out.push(Condition {
                    i,
                    a_i: -unit,
                    j: Some((j, unit)),
                    b,
                });
            }
        }
        // Uncontrolled agents: few; each is checked against every cooperative agent in reach.
        for u in other {
            let w = u.velocity.xy();
            let du = u.separation_m.map_or(d, |s| s.max(d));
            let u_reach = reach(g, du, vmax + w.norm());
            let zu = u.position.xy();
            for (i, &zi) in z.iter().enumerate() {
                if (zi - zu).norm() >= u_reach {
                    continue;
                }
                // -p^ . v_i <= gamma h / (2 |p|) - p^ . w
                let (unit, b) = pair(zi, zu, (coop[i].id, u.id), du);
                out.push(Condition {
                    i,
                    a_i: -unit,
                    j: None,
                    b: b - dot(unit, w),
                });
            }
        }
        if let Some([x0, y0, x1, y1]) = o.fence_m {
            let near_wall = vmax / g;
            for (i, &zi) in z.iter().enumerate() {
                for (a, margin) in [
                    (C64::new(-1.0, 0.0), zi.re - x0),
                    (C64::new(1.0, 0.0), x1 - zi.re),
                    (C64::new(0.0, -1.0), zi.im - y0),
                    (C64::new(0.0, 1.0), y1 - zi.im),
                ] {
                    if margin < near_wall {
                        out.push(Condition {
                            i,
                            a_i: a,
                            j: None,
                            b: g * margin,
                        });
                    }
                }
            }
        }
        out
    }

    /// Least squares over `members` under conditions `conds` (indices into `cands`) with
    /// slacks, the speed cone and, with `max_dv`, the cone of reachable velocities around
    /// `current`. `None` when the solver does not finish.
    fn solve(
        &self,
        members: &[usize],
        conds: &[usize],
        cands: &[Condition],
        nominal: &[C64],
        current: &[C64],
        max_dv: Option<f64>,
    ) -> Option<(Vec<C64>, Vec<f64>)> {
        let o = self.opts;
        let n = members.len();
        let k = conds.len();
        let nv = 2 * n + k;
        let local = |m: usize| members.binary_search(&m).ok();
        // Objective: 1/2 |v - u|^2 + w sum(s).
        let p = CscMatrix::new_from_triplets(
            nv,
            nv,
            (0..2 * n).collect(),
            (0..2 * n).collect(),
            vec![1.0; 2 * n],
        );
        let mut q = Vec::with_capacity(nv);
        for &m in members {
            q.push(-nominal[m].re);
            q.push(-nominal[m].im);
        }
        q.extend(std::iter::repeat_n(o.slack_weight, k));
        let (mut rows, mut cols, mut vals) = (Vec::new(), Vec::new(), Vec::new());
        let mut b = Vec::new();
        let mut put = |r: usize, c: usize, x: f64| {
            rows.push(r);
            cols.push(c);
            vals.push(x);
        };
        for (r, &c) in conds.iter().enumerate() {
            let cond = &cands[c];
            let li = local(cond.i)?;
            put(r, 2 * li, cond.a_i.re);
            put(r, 2 * li + 1, cond.a_i.im);
            if let Some((j, a_j)) = cond.j {
                let lj = local(j)?;
                put(r, 2 * lj, a_j.re);
                put(r, 2 * lj + 1, a_j.im);
            }
            put(r, 2 * n + r, -1.0);
            b.push(cond.b);
        }
        for r in 0..k {
            put(k + r, 2 * n + r, -1.0);
            b.push(0.0);
        }
        let base = 2 * k;
        for l in 0..n {
            // (v_max, v_x, v_y) in the second-order cone.
            b.push(o.speed_limit_mps);
            put(base + 3 * l + 1, 2 * l, -1.0);
            b.push(0.0);
            put(base + 3 * l + 2, 2 * l + 1, -1.0);
            b.push(0.0);
        }
        let mut m = base + 3 * n;
        if let Some(dv) = max_dv {
            for (l, &mm) in members.iter().enumerate() {
                // (dv, v - current) in the second-order cone.
                b.push(dv);
                put(m + 3 * l + 1, 2 * l, -1.0);
                b.push(-current[mm].re);
                put(m + 3 * l + 2, 2 * l + 1, -1.0);
                b.push(-current[mm].im);
            }
            m += 3 * n;
        }
        let a = CscMatrix::new_from_triplets(m, nv, rows, cols, vals);
        let cones_per = if max_dv.is_some() { 2 * n } else { n };
        let mut cones: Vec<SupportedConeT<f64>> = Vec::with_capacity(1 + cones_per);
        if k > 0 {
            cones.push(SupportedConeT::NonnegativeConeT(2 * k));
        }
        cones.extend(std::iter::repeat_n(
            SupportedConeT::SecondOrderConeT(3),
            cones_per,
        ));
        let settings = DefaultSettings {
            verbose: false,
            // One thread: the station's tick has its own core budget, and results must not
            // depend on scheduling.
            max_threads: 1,
            ..DefaultSettings::default()
        };
        let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings).ok()?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            _ => return None,
        }
        let x = &solver.solution.x;
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        let vel = (0..n)
            .map(|l| {
                let z = C64::new(x[2 * l], x[2 * l + 1]);
                // The cone holds to the solver's accuracy; the limit holds exactly.
                let s = z.norm();
                if s > o.speed_limit_mps {
                    z * (o.speed_limit_mps / s)
                } else {
                    z
                }
            })
            .collect();
        let slack = (0..k).map(|r| x[2 * n + r].max(0.0)).collect();
        Some((vel, slack))
    }
}

/// Distance beyond which a condition with gain `g` (1/s) and separation `d` (m) between
/// bodies closing at `speed` (m/s) cannot bind: `g (r^2 - d^2) / (2 r) >= speed`.
fn reach(g: f64, d: f64, speed: f64) -> f64 {
    (speed + (speed * speed + g * g * d * d).sqrt()) / g
}

/// Every cooperative agent in an active condition (sorted) and the active conditions.
fn all_active(n: usize, cands: &[Condition], active: &[bool]) -> (Vec<usize>, Vec<usize>) {
    let mut touched = vec![false; n];
    let mut conds = Vec::new();
    for (c, cond) in cands.iter().enumerate() {
        if active[c] {
            conds.push(c);
            touched[cond.i] = true;
            if let Some((j, _)) = cond.j {
                touched[j] = true;
            }
        }
    }
    let members = (0..n).filter(|&m| touched[m]).collect();
    (members, conds)
}

/// Groups of cooperative agents linked by active conditions (union-find), each with its
/// conditions, ordered by their lowest member: `(members sorted, condition indices)`.
fn groups(n: usize, cands: &[Condition], active: &[bool]) -> Vec<(Vec<usize>, Vec<usize>)> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    for (c, cond) in cands.iter().enumerate() {
        if !active[c] {
            continue;
        }
        if let Some((j, _)) = cond.j {
            let (a, b) = (find(&mut parent, cond.i), find(&mut parent, j));
            if a != b {
                parent[a.max(b)] = a.min(b);
            }
        }
    }
    let mut by_root: std::collections::BTreeMap<usize, (Vec<usize>, Vec<usize>)> =
        std::collections::BTreeMap::new();
    for (c, cond) in cands.iter().enumerate() {
        if active[c] {
            let r = find(&mut parent, cond.i);
            by_root.entry(r).or_default().1.push(c);
        }
    }
    for m in 0..n {
        let r = find(&mut parent, m);
        if let Some(g) = by_root.get_mut(&r) {
            g.0.push(m);
        }
    }
    by_root.into_values().collect()
}
