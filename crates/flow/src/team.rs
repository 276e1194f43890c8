//! One team flying a field: the part SNCF, TVNC and TVC share (Algorithm 1 with the fixes of
//! notes §2.3-§2.5).
//!
//! - **Re-mapping** (every replan): each agent's planned position is mapped to `(phi, psi)` in
//!   the new field. An agent inside an exclusion disc would land on the interior branch of
//!   `f^{-1}` (its streamline circles the singular agent), so it is switched to *escaping*
//!   instead: it moves radially out of the disc at the speed limit and joins the flow, with a
//!   new replan and certificate, once it is `escape_margin` outside.
//! - **Stagnation nudging**: an agent whose `psi` is within `nudge_margin` of a body's dividing
//!   streamline (and which has not yet passed that body) would run into the front stagnation
//!   point, where `f' = 0` and the inverse map breaks down, and its speed `r / |f'|` would
//!   force the whole team's rate down. It is moved to `psi* +- nudge_margin`, on the side it
//!   already is (exactly on it: the side with more room to its teammates, then `+`, the left
//!   of the flow), unless that would put it within `nudge_margin` of a teammate in the
//!   `(phi, psi)` plane; then the other side is tried (see [`nudge_psis`]).
//! - **Prediction**: in a fixed field each agent's next point is extrapolated (cubic in `phi`)
//!   from its last four, so a steady tick is usually one batched evaluation of the field per
//!   agent; Newton (batched for its first step) finishes the rest.
//! - **Advance**: every flow agent gets `phi += r dt` with one common rate `r`, which keeps the
//!   formation rigid in the `(phi, psi)` plane (Theorem 1). Physical speed is `r / |f'|`, so
//!   `r` starts at `min(v, 0.98 v_max min |f'|)` and is cut further if any solved step still
//!   exceeds `v_max`.
//! - **Step check**: every planned step is checked against every disc. Cheaply first: if both
//!   ends are at least `sqrt((Delta - tol)^2 + L^2 / 4)` from a centre, the segment of length
//!   `L` cannot come closer than `Delta - tol`; otherwise the exact segment distance decides.
//!   A failed check, or a Newton failure, holds the whole team for the tick (a common rate of
//!   zero, which keeps the formation rigid) and raises a warning.

use std::collections::HashMap;

use crate::certificate::{CertificateOptions, certify};
use crate::farfield::{Evaluate, FarFieldOptions, FastEval, FastField};
use crate::field::{C64, Eval, Field, FieldOptions, Mag};
use crate::geom::Point3;
use crate::newton::{NewtonError, NewtonOptions, Solution, invert, invert_with};
use crate::planner::{AgentId, Phase, Setpoint, TeamAgent, TeamDiagnostics, TeamId, Warning};

/// Settings shared by the analytic planners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowConfig {
    /// Nominal sliding speed `v_l`: the `phi` rate, metres per second in the `(phi, psi)`
    /// plane (about the physical speed far from any body).
    pub speed_mps: f64,
    /// Physical speed limit of any planned agent, metres per second, world frame.
    pub speed_limit_mps: f64,
    /// Tracking error bound `eta`, metres.
    pub tracking_error_m: f64,
    /// Agent radius `mu`, metres.
    pub agent_radius_m: f64,
    /// Longest time step taken in one tick, seconds (a late tick does not teleport agents).
    pub max_dt_s: f64,
    /// `psi` offset from a dividing streamline below which an agent is nudged, metres.
    pub nudge_margin_m: f64,
    /// Distance outside a disc an escaping agent reaches before it joins the flow, metres.
    pub escape_margin_m: f64,
    /// Inverse-map options.
    pub newton: NewtonOptions,
    /// Field-building options.
    pub field: FieldOptions,
    /// Certificate options.
    pub certificate: CertificateOptions,
    /// Fast evaluation of a field that stays the same from tick to tick (see
    /// [`crate::farfield`]); it never replaces the exact step check.
    pub far_field: FarFieldOptions,
}

impl Default for FlowConfig {
    /// `v = 0.3 m/s` (the paper's TVC speed), limit 0.5 m/s, `eta = mu = 0.05 m`,
    /// `dt <= 0.1 s`, nudge and escape margins `eta + mu = 0.1 m`, default sub-options.
    fn default() -> Self {
        FlowConfig {
            speed_mps: 0.3,
            speed_limit_mps: 0.5,
            tracking_error_m: 0.05,
            agent_radius_m: 0.05,
            max_dt_s: 0.1,
            nudge_margin_m: 0.1,
            escape_margin_m: 0.1,
            newton: NewtonOptions::default(),
            field: FieldOptions::default(),
            certificate: CertificateOptions::default(),
            far_field: FarFieldOptions::default(),
        }
    }
}

/// Planned state of one agent.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AgentState {
    pub id: AgentId,
    /// Planned horizontal position, metres, world frame.
    pub z: C64,
    /// Held altitude, metres.
    pub altitude: f64,
    pub goal: C64,
    pub phase: Phase,
    /// Position in the current field's frame, and `(phi, psi)` with `f`, `f'` there.
    pub zf: C64,
    pub w: C64,
    pub ev: Eval,
    /// The three previous `(phi, Z)` on the current streamline (flow frame), newest first,
    /// for the predictor; cleared whenever the field or the streamline changes.
    pub hist: [Option<(f64, C64)>; 3],
    /// Velocity feed-forward of the last tick, world frame, m/s.
    pub velocity: C64,
}

/// A team and its field.
#[derive(Debug, Clone)]
pub(crate) struct TeamFlow {
    pub id: TeamId,
    pub agents: Vec<AgentState>,
    pub field: Option<Field>,
    /// Cells of the fast evaluation, for as long as they match `field`.
    pub fast: Option<FastField>,
    pub diag: TeamDiagnostics,
}

impl TeamFlow {
    pub fn new(id: TeamId) -> Self {
        TeamFlow {
            id,
            agents: Vec::new(),
            field: None,
            fast: None,
            diag: TeamDiagnostics {
                team: id,
                beta: true,
                theta_rad: 0.0,
                phi_rate: 0.0,
                bodies: 0,
                replanned: false,
                certificate: None,
                newton_iterations: 0,
                newton_iterations_max: 0,
            },
        }
    }

    /// Match the planned agents to this tick's list: new agents start at their measured
    /// position, missing ones are dropped, order follows the input. Returns whether an agent
    /// was added. Warns when a measured position strays further than `eta` from the plan.
    pub fn sync(&mut self, input: &[TeamAgent], eta: f64, warnings: &mut Vec<Warning>) -> bool {
        // Common case: the same agents in the same order as last tick.
        if self.agents.len() == input.len()
            && self.agents.iter().zip(input).all(|(s, a)| s.id == a.id)
        {
            for (s, a) in self.agents.iter_mut().zip(input) {
                s.goal = a.goal.xy();
                let err = (a.position.xy() - s.z).mag();
                if err > eta {
                    warnings.push(Warning::TrackingError {
                        agent: a.id,
                        error: err,
                    });
                }
            }
            return false;
        }
        let mut added = false;
        let mut next = Vec::with_capacity(input.len());
        // Lookup only (never iterated), so the map's order cannot leak into the plan.
        let known: HashMap<AgentId, usize> = self
            .agents
            .iter()
            .enumerate()
            .map(|(i, s)| (s.id, i))
            .collect();
        for a in input {
            let goal = a.goal.xy();
            match known.get(&a.id).and_then(|&i| self.agents.get(i)) {
                Some(s) => {
                    let mut s = *s;
                    s.goal = goal;
                    let err = (a.position.xy() - s.z).mag();
                    if err > eta {
                        warnings.push(Warning::TrackingError {
                            agent: a.id,
                            error: err,
                        });
                    }
                    next.push(s);
                }
                None => {
                    added = true;
                    let z = a.position.xy();
                    next.push(AgentState {
                        id: a.id,
                        z,
                        altitude: a.position.z,
                        goal,
                        // Joins the flow at the next re-map (or escapes first).
                        phase: Phase::Escaping,
                        zf: z,
                        w: z,
                        ev: Eval {
                            f: z,
                            df: C64::new(1.0, 0.0),
                            margin_sq: f64::INFINITY,
                        },
                        hist: [None, None, None],
                        velocity: C64::new(0.0, 0.0),
                    });
                }
            }
        }
        self.agents = next;
        added
    }

    /// Whether an escaping agent is now clear of every disc by the escape margin.
    pub fn escape_done(&self, cfg: &FlowConfig) -> bool {
        let Some(field) = &self.field else {
            return self.agents.iter().any(|a| a.phase == Phase::Escaping);
        };
        self.agents.iter().any(|a| {
            a.phase == Phase::Escaping
                && field.clearance(field.to_frame(a.z)) >= cfg.escape_margin_m * (1.0 - 1e-9)
        })
    }

    /// Install `field` and re-map every flow or escaping agent into it; nudge, then certify.
    /// `max_nudge` caps one nudge's `|dpsi|` (metres): the time-varying modes re-map every
    /// tick and pass `v_max dt`, so a dividing streamline sweeping through the team pushes it
    /// aside at no more than the speed limit; SNCF replans rarely and nudges in one step.
    pub fn remap(
        &mut self,
        field: Field,
        cfg: &FlowConfig,
        max_nudge: Option<f64>,
        warnings: &mut Vec<Warning>,
    ) {
        let newton = cfg.newton;
        for a in self.agents.iter_mut() {
            if !matches!(a.phase, Phase::Flow | Phase::Escaping) {
                continue;
            }
            let zf = field.to_frame(a.z);
            let was_escaping = a.phase == Phase::Escaping;
            // Only distances below the threshold that matters are computed exactly.
            let watch = if was_escaping {
                cfg.escape_margin_m * (1.0 - 1e-9)
            } else {
                0.0
            };
            let clearance = field.clearance_below(zf, watch).unwrap_or(f64::INFINITY);
            if clearance < 0.0 {
                if !was_escaping {
                    warnings.push(Warning::InsideZone {
                        agent: a.id,
                        depth: -clearance,
                    });
                }
                a.phase = Phase::Escaping;
                continue;
            }
            if was_escaping && clearance < cfg.escape_margin_m * (1.0 - 1e-9) {
                continue;
            }
            a.phase = Phase::Flow;
            a.zf = zf;
        }
        // Map the flow agents in one batched pass.
        let idx: Vec<usize> = (0..self.agents.len())
            .filter(|&i| self.agents[i].phase == Phase::Flow)
            .collect();
        let zs: Vec<C64> = idx.iter().map(|&i| self.agents[i].zf).collect();
        let mut evals = Vec::with_capacity(zs.len());
        field.eval_many(&zs, &mut evals);
        for (&i, e) in idx.iter().zip(evals) {
            let a = &mut self.agents[i];
            a.ev = e;
            a.w = e.f;
            a.hist = [None, None, None];
        }
        // Stagnation nudging (notes §2.3).
        let flow: Vec<usize> = (0..self.agents.len())
            .filter(|&i| self.agents[i].phase == Phase::Flow)
            .collect();
        let zfs: Vec<C64> = flow.iter().map(|&i| self.agents[i].zf).collect();
        let ws: Vec<C64> = flow.iter().map(|&i| self.agents[i].w).collect();
        let targets = nudge_psis(&field, &zfs, &ws, cfg.nudge_margin_m);
        for (k, &i) in flow.iter().enumerate() {
            let a = &mut self.agents[i];
            let mut target = targets[k];
            if let Some(cap) = max_nudge {
                target = a.w.im + (target - a.w.im).clamp(-cap, cap);
            }
            if target == a.w.im {
                continue;
            }
            let w = C64::new(a.w.re, target);
            match invert(&field, w, a.zf, Some(a.ev), &newton) {
                Ok(sol) => {
                    warnings.push(Warning::Nudged {
                        agent: a.id,
                        dpsi: target - a.w.im,
                    });
                    a.zf = sol.z;
                    a.ev = sol.eval;
                    a.w = w;
                    a.z = field.to_world(sol.z);
                }
                Err(error) => warnings.push(Warning::NewtonFailed { agent: a.id, error }),
            }
        }
        let (ws, ids): (Vec<C64>, Vec<AgentId>) = self
            .agents
            .iter()
            .filter(|a| a.phase == Phase::Flow)
            .map(|a| (a.w, a.id))
            .unzip();
        let cert = certify(
            &field,
            &ws,
            &ids,
            cfg.tracking_error_m,
            cfg.agent_radius_m,
            &cfg.certificate,
        );
        if !cert.passed {
            warnings.push(Warning::CertificateFailed {
                team: self.id,
                bound: cert.d_min_bound,
                required: cert.required,
            });
        }
        self.diag.bodies = field.bodies().len();
        self.diag.theta_rad = field.theta();
        self.diag.replanned = true;
        self.diag.certificate = Some(cert);
        self.field = Some(field);
    }

    /// Move escaping agents radially out of the disc they are in, at the speed limit.
    pub fn advance_escapes(&mut self, dt: f64, cfg: &FlowConfig) {
        let Some(field) = &self.field else {
            for a in self
                .agents
                .iter_mut()
                .filter(|a| a.phase == Phase::Escaping)
            {
                a.velocity = C64::new(0.0, 0.0);
            }
            return;
        };
        for a in self
            .agents
            .iter_mut()
            .filter(|a| a.phase == Phase::Escaping)
        {
            let zf = field.to_frame(a.z);
            let want = cfg.escape_margin_m;
            // The body we are most inside of (relative to the target distance).
            let worst = field
                .bodies()
                .iter()
                .map(|b| (b, (zf - b.centre).mag() - b.radius - want))
                .filter(|(_, gap)| *gap < 0.0)
                .min_by(|x, y| x.1.total_cmp(&y.1));
            let Some((body, gap)) = worst else {
                a.velocity = C64::new(0.0, 0.0);
                continue;
            };
            let rel = zf - body.centre;
            let dir = if rel.mag() > 1e-12 {
                rel / rel.mag()
            } else {
                C64::new(0.0, 1.0)
            };
            let step = (-gap).min(cfg.speed_limit_mps * dt);
            let new = zf + dir * step;
            a.velocity = if dt > 0.0 {
                field.to_world(dir * cfg.speed_limit_mps)
            } else {
                C64::new(0.0, 0.0)
            };
            a.z = field.to_world(new);
            if step < cfg.speed_limit_mps * dt {
                // Arrived this tick: no velocity carried into the join.
                a.velocity = C64::new(0.0, 0.0);
            }
        }
    }

    /// Algorithm 1 for the flow agents with a common `phi` rate; see the module docs.
    pub fn advance_flow(&mut self, dt: f64, cfg: &FlowConfig, warnings: &mut Vec<Warning>) {
        self.diag.newton_iterations = 0;
        self.diag.newton_iterations_max = 0;
        self.diag.phi_rate = 0.0;
        let Some(field) = &self.field else { return };
        let flow: Vec<usize> = (0..self.agents.len())
            .filter(|&i| self.agents[i].phase == Phase::Flow)
            .collect();
        if flow.is_empty() {
            return;
        }
        let limit = cfg.speed_limit_mps;
        let min_df = flow
            .iter()
            .map(|&i| self.agents[i].ev.df.mag())
            .fold(f64::INFINITY, f64::min);
        // 2 % below the limit at the current points, so |f'| shrinking along the step rarely
        // forces a second solve.
        let mut rate = cfg.speed_mps.min(0.98 * limit * min_df).max(0.0);
        let check_tol = cfg.field.check_tolerance_m;
        // The fast evaluation serves a field already flown for a tick (so a field rebuilt
        // every tick never pays for cells it would use once), with the Newton tolerance cut by
        // its bound: a point converged in it is converged in the exact field.
        let mut fast_newton = cfg.newton;
        let fast = match &mut self.fast {
            Some(ff) if ff.matches(field) && cfg.newton.tolerance > ff.tolerance() => {
                fast_newton.tolerance = cfg.newton.tolerance - ff.tolerance();
                let step = rate * dt;
                ff.prepare(
                    field,
                    flow.iter().flat_map(|&i| {
                        let a = &self.agents[i];
                        let ahead = if a.ev.df.norm_sqr() > 1e-12 {
                            a.zf + C64::new(step, 0.0) / a.ev.df
                        } else {
                            a.zf
                        };
                        [a.zf, ahead]
                    }),
                );
                Some(&*ff)
            }
            Some(ff) if ff.matches(field) => None,
            _ => {
                self.fast = FastField::new(field, &cfg.far_field);
                None
            }
        };
        let mut solved: Vec<(C64, Eval)> = Vec::with_capacity(flow.len());
        let mut iters_sum = 0u32;
        let mut iters_max = 0u32;
        for attempt in 0..4 {
            solved.clear();
            iters_sum = 0;
            iters_max = 0;
            if dt > 0.0 && rate > 0.0 {
                let dphi = rate * dt;
                let olds: Vec<Job> = flow
                    .iter()
                    .map(|&i| {
                        let a = &self.agents[i];
                        let w = a.w + dphi;
                        Job {
                            w,
                            z: a.zf,
                            eval: a.ev,
                            guess: predict(a, w.re),
                        }
                    })
                    .collect();
                let solved_batch = match fast {
                    Some(ff) => solve_batch(&FastEval { field, fast: ff }, &olds, &fast_newton),
                    None => solve_batch(field, &olds, &cfg.newton),
                };
                match solved_batch {
                    Ok(sols) => {
                        for sol in sols {
                            iters_sum += sol.iterations;
                            iters_max = iters_max.max(sol.iterations);
                            solved.push((sol.z, sol.eval));
                        }
                    }
                    Err((k, error)) => {
                        warnings.push(Warning::NewtonFailed {
                            agent: self.agents[flow[k]].id,
                            error,
                        });
                        self.hold();
                        return;
                    }
                }
            } else {
                solved.extend(flow.iter().map(|&i| (self.agents[i].zf, self.agents[i].ev)));
            }
            // Fastest planned speed: the step itself and the feed-forward at its end.
            let mut fastest = 0.0f64;
            for (k, &i) in flow.iter().enumerate() {
                let (z, e) = solved[k];
                let ff = rate / e.df.mag();
                let secant = if dt > 0.0 {
                    (z - self.agents[i].zf).mag() / dt
                } else {
                    0.0
                };
                fastest = fastest.max(ff).max(secant);
            }
            if fastest > limit * (1.0 + 1e-9) && attempt < 3 {
                rate *= 0.99 * limit / fastest;
                continue;
            }
            break;
        }
        if rate < cfg.speed_mps * (1.0 - 1e-12) {
            warnings.push(Warning::SpeedLimited {
                team: self.id,
                phi_rate: rate,
            });
        }
        // Step check against every disc.
        for (k, &i) in flow.iter().enumerate() {
            let a = &self.agents[i];
            let (z, e) = solved[k];
            let quarter = (z - a.zf).norm_sqr() / 4.0;
            if e.margin_sq >= quarter && a.ev.margin_sq >= quarter {
                continue;
            }
            let clearance = field.segment_clearance(a.zf, z);
            if clearance < -check_tol {
                warnings.push(Warning::StepRejected {
                    agent: a.id,
                    clearance,
                });
                self.hold();
                return;
            }
        }
        for (k, &i) in flow.iter().enumerate() {
            let (z, e) = solved[k];
            let a = &mut self.agents[i];
            if dt > 0.0 && rate > 0.0 {
                a.hist = [Some((a.w.re, refined(a))), a.hist[0], a.hist[1]];
            }
            a.zf = z;
            a.ev = e;
            a.w += rate * dt;
            a.z = field.to_world(z);
            a.velocity = field.to_world(C64::new(rate, 0.0) / e.df);
        }
        self.diag.phi_rate = rate;
        self.diag.newton_iterations = iters_sum;
        self.diag.newton_iterations_max = iters_max;
    }

    /// Keep every flow agent where it is this tick.
    fn hold(&mut self) {
        for a in self.agents.iter_mut().filter(|a| a.phase == Phase::Flow) {
            a.velocity = C64::new(0.0, 0.0);
        }
        self.diag.phi_rate = 0.0;
    }

    /// Append this team's setpoints.
    pub fn emit(&self, out: &mut Vec<Setpoint>) {
        out.extend(self.agents.iter().map(|a| Setpoint {
            id: a.id,
            team: self.id,
            position: Point3::from_xy(a.z, a.altitude),
            velocity: Point3::from_xy(a.velocity, 0.0),
            phase: a.phase,
        }));
    }
}

/// One inverse-map job of [`solve_batch`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Job {
    /// Target `(phi, psi)`, metres.
    pub w: C64,
    /// Last solved point (flow frame) and `f`, `f'` there.
    pub z: C64,
    pub eval: Eval,
    /// A better start than Euler's, if the caller has one.
    pub guess: Option<C64>,
}

/// The agent's point with one more Newton correction (no new evaluation): its error is the
/// square of the solve's, so extrapolating from such points does not amplify the tolerance.
fn refined(a: &AgentState) -> C64 {
    if a.ev.df.norm_sqr() > 1e-12 {
        a.zf + (a.w - a.ev.f) / a.ev.df
    } else {
        a.zf
    }
}

/// Cubic extrapolation of the agent's streamline `Z(phi)` to `phi` through its last four
/// solved points, when it has them: accurate to `O(dphi^4)`, so the first evaluation usually
/// meets the tolerance and the tick costs one pass over the bodies. With one or two points of
/// history, the Hermite polynomial through them and the current point with its slope
/// `dZ/dphi = 1 / f'` (quadratic or cubic) instead; with none, `None` (the caller's Euler
/// step is that polynomial's linear case).
fn predict(a: &AgentState, phi: f64) -> Option<C64> {
    let [Some(h1), Some(h2), Some(h3)] = a.hist else {
        return predict_hermite(a, phi);
    };
    let pts = [(a.w.re, refined(a)), h1, h2, h3];
    let mut z = C64::new(0.0, 0.0);
    for (i, &(pi, zi)) in pts.iter().enumerate() {
        let mut l = 1.0;
        for (j, &(pj, _)) in pts.iter().enumerate() {
            if i != j {
                let d = pi - pj;
                if d == 0.0 {
                    return None;
                }
                l *= (phi - pj) / d;
            }
        }
        z += zi * l;
    }
    Some(z)
}

/// See [`predict`]: Newton's divided differences on the nodes `phi_0, phi_0, phi_1[, phi_2]`.
fn predict_hermite(a: &AgentState, phi: f64) -> Option<C64> {
    let h1 = a.hist[0]?;
    if a.ev.df.norm_sqr() <= 1e-12 {
        return None;
    }
    let x0 = a.w.re;
    let mut xs = [x0, x0, h1.0, 0.0];
    let mut dd = [refined(a), refined(a), h1.1, C64::new(0.0, 0.0)];
    let mut n = 3;
    if let Some(h2) = a.hist[1] {
        xs[3] = h2.0;
        dd[3] = h2.1;
        n = 4;
    }
    // First column: the slope at the double node, plain differences elsewhere.
    let slope = C64::new(1.0, 0.0) / a.ev.df;
    for level in 1..n {
        for i in (level..n).rev() {
            let span = xs[i] - xs[i - level];
            dd[i] = if span == 0.0 {
                if level != 1 {
                    return None;
                }
                slope
            } else {
                (dd[i] - dd[i - 1]) / span
            };
        }
    }
    // Newton form, nested.
    let mut z = dd[n - 1];
    for i in (0..n - 1).rev() {
        z = z * (phi - xs[i]) + dd[i];
    }
    z.is_finite().then_some(z)
}

/// Solve `f(Z) = w` for every job, from its guess (or the Euler predictor
/// `Z + (w - f(Z)) / f'(Z)`). Two batched passes ([`Field::eval_many`]) cover the common case:
/// the start, then one Newton step from it, taken exactly as [`invert`] would take it; the
/// second pass only visits the points the first did not settle. Points not converged by then
/// finish in [`invert`]. On failure, the index of the first failing job and its error.
pub(crate) fn solve_batch<E: Evaluate + ?Sized>(
    field: &E,
    jobs: &[Job],
    opts: &NewtonOptions,
) -> Result<Vec<Solution>, (usize, NewtonError)> {
    let guesses: Vec<C64> = jobs
        .iter()
        .map(|j| match j.guess {
            Some(g) => g,
            None if j.eval.df.norm_sqr() > 1e-12 => j.z + (j.w - j.eval.f) / j.eval.df,
            None => j.z,
        })
        .collect();
    let mut evals = Vec::with_capacity(jobs.len());
    field.eval_many(&guesses, &mut evals);
    // Start points (predictor, or the old point if the predictor is inside a disc).
    let starts: Vec<(C64, Eval)> = jobs
        .iter()
        .zip(guesses.iter().zip(&evals))
        .map(|(j, (&g, &ge))| {
            if ge.margin_sq >= 0.0 {
                (g, ge)
            } else {
                (j.z, j.eval)
            }
        })
        .collect();
    // One Newton step from each start that is not already converged.
    let pending: Vec<usize> = (0..jobs.len())
        .filter(|&k| (jobs[k].w - starts[k].1.f).mag() > opts.tolerance)
        .collect();
    let steps: Vec<C64> = pending
        .iter()
        .map(|&k| {
            let (z, e) = starts[k];
            if e.df.norm_sqr() == 0.0 {
                return z;
            }
            let mut step = (jobs[k].w - e.f) / e.df;
            let len = step.mag();
            if len > opts.step_cap {
                step *= opts.step_cap / len;
            }
            z + step
        })
        .collect();
    field.eval_many(&steps, &mut evals);
    let mut out: Vec<Solution> = starts
        .iter()
        .map(|&(z, eval)| Solution {
            z,
            eval,
            iterations: 0,
        })
        .collect();
    for (p, &k) in pending.iter().enumerate() {
        let w = jobs[k].w;
        let (z0, e0) = starts[k];
        let (z1, e1) = (steps[p], evals[p]);
        let r0 = (w - e0.f).mag();
        let r1 = (w - e1.f).mag();
        out[k] = if e1.margin_sq >= 0.0 && r1 < r0 {
            if r1 <= opts.tolerance {
                Solution {
                    z: z1,
                    eval: e1,
                    iterations: 1,
                }
            } else {
                let sol = invert_with(field, w, z1, Some(e1), opts).map_err(|e| (k, e))?;
                Solution {
                    iterations: sol.iterations + 1,
                    ..sol
                }
            }
        } else {
            invert_with(field, w, z0, Some(e0), opts).map_err(|e| (k, e))?
        };
    }
    Ok(out)
}

/// `psi` of one point at `zf` (flow frame) moved off every dividing streamline it has not yet
/// passed, by `margin` metres; see [`nudge_psis`].
pub fn nudged_psi(field: &Field, zf: C64, psi: f64, margin: f64) -> f64 {
    let phi = field.eval(zf).f.re;
    nudge_psis(field, &[zf], &[C64::new(phi, psi)], margin)[0]
}

/// New `psi` values (metres) for points at `zfs` (flow frame) with `(phi, psi)` `ws`.
///
/// For each body, in index order, a point that has not passed it (`X < X_h + Delta_h`) and
/// whose `psi` is within `margin` of the dividing streamline `psi*` moves to `psi* + margin`
/// if it is on the `+` side, to `psi* - margin` if on the `-` side; a point on the line itself
/// (within 1 nm) takes the side with more room to the other points, `+` on a tie. Moving a point onto a
/// neighbour would trade a stagnation point for a collision, so a target closer than `margin`
/// (in the `(phi, psi)` plane) to another point's `(phi, psi)` is refused: the other side is
/// tried, and if both are taken the point keeps its `psi` (the caller warns). A target that
/// cannot be reached from the point is refused the same way: one across the dividing
/// streamline of a body the point is abeam of (see [`slit_blocks`]), whose exterior root lies
/// on the far side of that disc. A few rounds settle targets that land in another body's band.
/// Deterministic: points and bodies in index order.
pub fn nudge_psis(field: &Field, zfs: &[C64], ws: &[C64], margin: f64) -> Vec<f64> {
    let mut p: Vec<f64> = ws.iter().map(|w| w.im).collect();
    if margin <= 0.0 {
        return p;
    }
    // A point already nudged sits at exactly `margin`; rounding must not re-nudge it.
    let inner = margin * (1.0 - 1e-6);
    // `phi` extent of each body's slit, sampled only when a target would cross its line.
    let mut slits: Vec<Option<(f64, f64)>> = vec![None; field.bodies().len()];
    let mut reachable = |k: usize, psi: f64| {
        let (phi, from) = (ws[k].re, ws[k].im);
        field.bodies().iter().enumerate().all(|(h, b)| {
            let star = b.dividing_psi;
            if (from - star) * (psi - star) >= 0.0 {
                return true;
            }
            let (lo, hi) = *slits[h].get_or_insert_with(|| slit_phi_range(field, h));
            !slit_blocks(lo, hi, phi, margin)
        })
    };
    for _ in 0..4 {
        let mut moved = false;
        for b in field.bodies() {
            let star = b.dividing_psi;
            for k in 0..p.len() {
                if zfs[k].re >= b.centre.re + b.radius {
                    continue;
                }
                let off = p[k] - star;
                if off.abs() >= inner {
                    continue;
                }
                let free = |psi: f64, p: &[f64]| {
                    let target = C64::new(ws[k].re, psi);
                    p.iter().zip(ws).enumerate().all(|(j, (pj, wj))| {
                        j == k || (C64::new(wj.re, *pj) - target).mag() >= margin
                    })
                };
                let room = |psi: f64, p: &[f64]| {
                    let target = C64::new(ws[k].re, psi);
                    p.iter()
                        .zip(ws)
                        .enumerate()
                        .filter(|(j, _)| *j != k)
                        .map(|(_, (pj, wj))| (C64::new(wj.re, *pj) - target).mag())
                        .fold(f64::INFINITY, f64::min)
                };
                let (plus, minus) = (star + margin, star - margin);
                // Its own side; exactly on the line (straight behind), the side with more room
                // to its teammates, and `+` if that ties too.
                let (first, second) = if off.abs() <= 1e-9 {
                    if room(minus, &p) > room(plus, &p) {
                        (minus, plus)
                    } else {
                        (plus, minus)
                    }
                } else if off > 0.0 {
                    (plus, minus)
                } else {
                    (minus, plus)
                };
                if free(first, &p) && reachable(k, first) {
                    p[k] = first;
                    moved = true;
                } else if free(second, &p) && reachable(k, second) {
                    p[k] = second;
                    moved = true;
                }
            }
        }
        if !moved {
            break;
        }
    }
    p
}

/// `phi` range, metres, of body `h`'s boundary streamline: the slit its disc leaves in the
/// `(phi, psi)` plane. Sampled at 64 points on the circle; the extremes are the stagnation
/// points, where `phi` is flat, so the sampling error is second order.
fn slit_phi_range(field: &Field, h: usize) -> (f64, f64) {
    let Some(b) = field.bodies().get(h) else {
        return (f64::INFINITY, f64::NEG_INFINITY);
    };
    (0..64)
        .map(|i| {
            let z = b.centre + C64::from_polar(b.radius, i as f64 * std::f64::consts::TAU / 64.0);
            field.eval(z).f.re
        })
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), phi| {
            (lo.min(phi), hi.max(phi))
        })
}

/// Whether a point at `phi` is abeam of a slit spanning `[lo, hi]` (metres): a vertical move
/// in the `(phi, psi)` plane across its line then has no exterior path, since `f` maps the
/// outside of the discs onto the plane minus the slits. A quarter `margin` of padding covers
/// the sampling and keeps such moves off the stagnation points, where a small change of `psi`
/// swings `Z` around the front of the disc.
fn slit_blocks(lo: f64, hi: f64, phi: f64, margin: f64) -> bool {
    let pad = 0.25 * margin;
    phi >= lo - pad && phi <= hi + pad
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::Disc;

    fn agent(id: u32, x: f64, y: f64) -> TeamAgent {
        TeamAgent {
            id: AgentId(id),
            position: Point3::new(x, y, 1.0),
            goal: Point3::new(x + 10.0, y, 1.0),
        }
    }

    fn cylinder(x: f64, y: f64) -> Field {
        Field::build(
            0.0,
            &[Disc {
                centre: C64::new(x, y),
                radius: 0.4,
            }],
            &FieldOptions::default(),
        )
        .unwrap()
    }

    #[test]
    fn agent_inside_a_zone_escapes_then_joins() {
        let cfg = FlowConfig::default();
        let mut team = TeamFlow::new(TeamId(0));
        let mut w = Vec::new();
        team.sync(&[agent(1, 0.1, 0.05), agent(2, -2.0, 1.0)], 0.05, &mut w);
        team.remap(cylinder(0.0, 0.0), &cfg, None, &mut w);
        assert_eq!(team.agents[0].phase, Phase::Escaping);
        assert_eq!(team.agents[1].phase, Phase::Flow);
        let mut ticks = 0;
        while !team.escape_done(&cfg) {
            team.advance_escapes(0.01, &cfg);
            team.advance_flow(0.01, &cfg, &mut w);
            ticks += 1;
            assert!(ticks < 200, "escape must finish");
            // Radial: the direction from the centre never changes.
            let z = team.agents[0].z;
            assert!((z.arg() - 0.05f64.atan2(0.1)).abs() < 1e-9);
        }
        let field = team.field.clone().unwrap();
        team.remap(field, &cfg, None, &mut w);
        assert_eq!(team.agents[0].phase, Phase::Flow);
        let r = team.agents[0].z.mag();
        assert!(r >= 0.4 + cfg.escape_margin_m - 1e-9, "{r}");
        // On the exterior branch: psi matches the exterior point, and the next step works.
        team.advance_flow(0.01, &cfg, &mut w);
        assert!(team.agents[0].z.mag() >= 0.4);
        assert!(
            !w.iter().any(|x| matches!(x, Warning::NewtonFailed { .. })),
            "{w:?}"
        );
    }

    #[test]
    fn stagnation_agent_is_nudged_and_keeps_moving() {
        // Straight behind (upstream of) a failed agent, exactly on its dividing streamline.
        let cfg = FlowConfig::default();
        let mut team = TeamFlow::new(TeamId(0));
        let mut w = Vec::new();
        team.sync(&[agent(1, -1.5, 0.0)], 0.05, &mut w);
        team.remap(cylinder(0.0, 0.0), &cfg, None, &mut w);
        let a = team.agents[0];
        assert!(
            (a.w.im - 0.1).abs() < 1e-12,
            "nudged to the + side: {}",
            a.w.im
        );
        assert!(w.iter().any(|x| matches!(x, Warning::Nudged { .. })));
        let mut last = team.agents[0].z;
        for _ in 0..2000 {
            team.advance_flow(0.01, &cfg, &mut w);
            let z = team.agents[0].z;
            let step = (z - last).mag();
            assert!(step > 0.3 * 0.01 * 0.45, "never stops: step {step}");
            assert!(z.mag() >= 0.4 - 1e-3);
            last = z;
        }
        assert!(last.re > 2.0, "passed the failed agent: {last}");
        assert!(!w.iter().any(|x| matches!(
            x,
            Warning::NewtonFailed { .. } | Warning::StepRejected { .. }
        )));
    }

    #[test]
    fn nudging_never_lands_on_a_teammate() {
        let field = cylinder(0.0, 0.0);
        // On the line; 5 cm above it; one already past; one exactly where the first would go.
        let zfs = [
            C64::new(-2.0, 0.0),
            C64::new(-3.0, 0.05),
            C64::new(1.0, 0.02),
        ];
        let ws: Vec<C64> = zfs.iter().map(|z| field.eval(*z).f).collect();
        let out = nudge_psis(&field, &zfs, &ws, 0.1);
        // On the line: the side away from its teammate (which is above it).
        assert!((out[0] + 0.1).abs() < 1e-12, "{out:?}");
        assert!((out[1] - 0.1).abs() < 1e-12, "its own side");
        assert_eq!(out[2], ws[2].im, "past the body: untouched");
        // Already nudged: nothing moves.
        let again: Vec<C64> = ws
            .iter()
            .zip(&out)
            .map(|(w, p)| C64::new(w.re, *p))
            .collect();
        assert_eq!(nudge_psis(&field, &zfs, &again, 0.1), out);
        // Slightly above the line, with a teammate sitting at the + target at the same phi:
        // the - side instead.
        let zfs = [C64::new(-2.0, 0.01), C64::new(-2.0, 0.1)];
        let mut ws: Vec<C64> = zfs.iter().map(|z| field.eval(*z).f).collect();
        ws[1] = C64::new(ws[0].re, ws[0].im + 0.1);
        let out = nudge_psis(&field, &zfs, &ws, 0.1);
        assert!((out[0] + 0.1).abs() < 1e-12, "{out:?}");
        assert_eq!(out[1], ws[1].im);
        // Exactly on the line with nobody around: + (the left of the flow).
        assert_eq!(nudged_psi(&field, C64::new(-2.0, 0.0), 0.0, 0.1), 0.1);
        // Below the line goes down.
        assert!((nudged_psi(&field, C64::new(-2.0, 0.0), -0.01, 0.1) + 0.1).abs() < 1e-12);
    }

    #[test]
    fn nudging_never_crosses_a_disc_the_point_is_beside() {
        // Found by the SNCF property test: a second failure ahead (A) whose dividing streamline
        // passes just below a point flying beside the first one (B). Its own (+) side of A's
        // line lies across B's line, whose exterior root is on the far side of B.
        let field = Field::build(
            0.0,
            &[
                Disc {
                    centre: C64::new(-0.6355, 0.0658),
                    radius: 0.4,
                },
                Disc {
                    centre: C64::new(-1.4825, 0.2686),
                    radius: 0.4,
                },
            ],
            &FieldOptions::default(),
        )
        .unwrap();
        let zf = C64::new(-1.4234, -0.1811);
        let e = field.eval(zf);
        let (a, b) = (
            field.bodies()[0].dividing_psi,
            field.bodies()[1].dividing_psi,
        );
        let margin = 0.1;
        assert!(e.f.im > a && e.f.im - a < margin, "in A's band, + side");
        assert!(
            e.f.im < b && a + margin > b,
            "A's + target is across B's line"
        );
        let out = nudge_psis(&field, &[zf], &[e.f], margin)[0];
        assert!((out - (a - margin)).abs() < 1e-12, "the - side of A: {out}");
        let s = invert(
            &field,
            C64::new(e.f.re, out),
            zf,
            Some(e),
            &NewtonOptions::default(),
        )
        .unwrap();
        assert!((s.z - zf).mag() < 0.2, "a local move: {}", s.z);
        // The refused target has no nearby exterior root: Newton gives up on it.
        let far = C64::new(e.f.re, b + margin);
        assert!(invert(&field, far, zf, Some(e), &NewtonOptions::default()).is_err());
    }

    #[test]
    fn step_check_guards_a_step_through_a_disc_with_the_fast_field() {
        // A 3 x 3 grid of failures, the fast evaluation forced on, and an agent whose state
        // makes the predictor land on the far side of the centre disc: the solve converges
        // there, and only the exact step check stands between it and the disc.
        let cfg = FlowConfig {
            speed_limit_mps: 1e6,
            far_field: FarFieldOptions {
                min_coefficients: 0,
                ..FarFieldOptions::default()
            },
            ..FlowConfig::default()
        };
        let discs: Vec<Disc> = (0..9)
            .map(|k| Disc {
                centre: C64::new(2.0 * (k % 3) as f64, 2.0 * (k / 3) as f64),
                radius: 0.4,
            })
            .collect();
        let field = Field::build(0.0, &discs, &cfg.field).unwrap();
        let (a, t) = (C64::new(1.5, 2.0), C64::new(2.5, 2.0));
        let dphi = cfg.speed_mps * 0.1;
        let w = field.eval(t).f - dphi;
        let mut team = TeamFlow::new(TeamId(0));
        let mut warnings = Vec::new();
        team.sync(&[agent(1, a.re, a.im)], 0.05, &mut warnings);
        team.fast = FastField::new(&field, &cfg.far_field);
        team.field = Some(field);
        let s = &mut team.agents[0];
        s.phase = Phase::Flow;
        s.zf = a;
        s.w = w;
        // refined(s) = a + (w - f) / f' = t, and every history point is t: the guess is t.
        s.ev = Eval {
            f: w - (t - a),
            df: C64::new(1.0, 0.0),
            margin_sq: -1.0,
        };
        s.hist = [
            Some((w.re - dphi, t)),
            Some((w.re - 2.0 * dphi, t)),
            Some((w.re - 3.0 * dphi, t)),
        ];
        team.advance_flow(0.1, &cfg, &mut warnings);
        assert!(
            team.fast.as_ref().unwrap().cell_count() > 0,
            "fast path used"
        );
        assert!(
            warnings
                .iter()
                .any(|x| matches!(x, Warning::StepRejected { clearance, .. } if *clearance < -0.3)),
            "{warnings:?}"
        );
        assert_eq!(team.agents[0].zf, a, "held");
        assert_eq!(team.diag.phi_rate, 0.0);
    }

    #[test]
    fn speed_limit_scales_the_common_rate() {
        let cfg = FlowConfig {
            speed_mps: 0.5,
            speed_limit_mps: 0.5,
            nudge_margin_m: 0.02,
            ..FlowConfig::default()
        };
        let mut team = TeamFlow::new(TeamId(0));
        let mut w = Vec::new();
        // One agent close to the dividing streamline (fast near the stagnation point), one far.
        team.sync(&[agent(1, -1.0, 0.03), agent(2, -1.0, 2.0)], 0.05, &mut w);
        team.remap(cylinder(0.0, 0.0), &cfg, None, &mut w);
        let gap0 = team.agents[0].w - team.agents[1].w;
        let mut limited = false;
        for _ in 0..300 {
            team.advance_flow(0.01, &cfg, &mut w);
            for a in &team.agents {
                assert!(
                    a.velocity.mag() <= 0.5 * (1.0 + 1e-6),
                    "{}",
                    a.velocity.mag()
                );
            }
            limited |= team.diag.phi_rate < 0.5 - 1e-9;
        }
        assert!(
            limited,
            "the rate must have been cut near the stagnation point"
        );
        // Both agents advanced phi by the same amount: rigid in the (phi, psi) plane.
        let gap = team.agents[0].w - team.agents[1].w;
        assert!((gap - gap0).mag() < 1e-12, "{gap} vs {gap0}");
        assert!(team.agents[0].w.re > -0.5, "and it moved");
    }
}
