//! The complex potential of one team: a unit uniform flow along the team's bulk direction plus
//! one exclusion body per singular agent.
//!
//! # Frames
//!
//! World positions are `z = x + j y` (metres, world frame, z up). A team with bulk direction
//! `theta` (radians, counter-clockwise from world +x) works in its *flow frame*
//! `Z = z e^{-j theta}`, where the uniform flow runs along +X. Everything inside a [`Field`]
//! (centres, coefficients, evaluation points) is in the flow frame; [`Field::to_frame`] and
//! [`Field::to_world`] convert.
//!
//! # The potential
//!
//! `f(Z) = phi + j psi = U Z + sum_h sum_{n=1..P_h} b_{h,n} (Z - Z_h)^{-n}`.
//!
//! `phi` and `psi` are in metres (a unit-speed uniform flow maps metres to metres). Agents slide
//! along `psi = const`. How the coefficients are chosen is the [`ExclusionModel`]:
//!
//! - [`ExclusionModel::CircleTheorem`] (the planner's model). With `U = 1` and a single body,
//!   `b_1 = Delta^2` makes the circle `|Z - Z_h| = Delta` a streamline exactly (the classical
//!   cylinder). With several bodies each doublet disturbs the others' circles (notes §2.2), so we
//!   apply Milne-Thomson's circle theorem to every body in turn: write the flow that body `h`
//!   *sees* (the uniform term plus every other body's terms) as a Taylor series
//!   `sum_n c_{h,n} (Z - Z_h)^n` about its centre; its image in the circle is
//!   `sum_n conj(c_{h,n}) Delta_h^{2n} (Z - Z_h)^{-n}`. On the circle the series and its image
//!   are complex conjugates, so `psi` is constant there: the circle is a streamline. Updating
//!   each body's image from the others' current images is a Gauss-Seidel fixed point (images of
//!   images, truncated at order `P_h`), which contracts for disjoint circles. The order is chosen
//!   per body from how close its nearest neighbour is (the background's nearest singularity is
//!   that pair's limit point, so the Taylor terms shrink like `rho^n`, `rho = Delta_h / distance
//!   to the limit point`); bodies too close for a short series are merged into one enclosing
//!   disc, which only enlarges the excluded set.
//! - [`ExclusionModel::Superposition`]: one plain doublet `Delta^2` per body, no images (the
//!   "normalised" literal form; kept to reproduce notes §2.2).
//! - [`ExclusionModel::PaperSummed`]: Eq. `MainTransformation` read literally, the uniform term
//!   summed once per singular agent (`U = H`); kept to reproduce notes §2.1.
//!
//! Because `f` is analytic outside the discs and `f'(Z) -> U` at infinity, `|f'|` on the whole
//! flown region peaks on the exclusion circles (maximum modulus), which the certificate samples.

use num_complex::Complex64;
use thiserror::Error;

/// Complex number `x + j y`; positions in metres, frame stated where used.
pub type C64 = Complex64;

/// `|z|` as `sqrt(re^2 + im^2)`: libm's `hypot` (behind `Complex::norm`) guards against
/// overflow we cannot meet at arena scale and was a third of a tick's time.
pub trait Mag {
    /// The modulus.
    fn mag(self) -> f64;
}

impl Mag for C64 {
    #[inline]
    fn mag(self) -> f64 {
        self.norm_sqr().sqrt()
    }
}

/// Largest multipole order a body may get; bodies that would need more are merged.
pub const MAX_ORDER_LIMIT: usize = 40;

/// One exclusion disc in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Disc {
    /// Centre `x + j y`, metres, world frame.
    pub centre: C64,
    /// Exclusion radius `Delta_h`, metres.
    pub radius: f64,
}

/// How the doublet strengths are chosen; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ExclusionModel {
    /// Circle-theorem images iterated between bodies: every exclusion circle is a streamline
    /// (up to the truncation tolerance). The planner's default.
    #[default]
    CircleTheorem,
    /// Plain superposition of one doublet `Delta^2` per body and one unit uniform flow.
    Superposition,
    /// The paper's Eq. `MainTransformation` literally: uniform term counted once per body.
    PaperSummed,
}

/// Tolerances and caps for building a [`Field`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldOptions {
    /// Which coefficients to use.
    pub model: ExclusionModel,
    /// Target relative size of the first neglected multipole term on a circle (dimensionless);
    /// sets each body's order `P_h` from `rho_h^(P_h + 1) <= order_tolerance`.
    pub order_tolerance: f64,
    /// Upper bound on any body's order `P_h`.
    pub max_order: usize,
    /// Bodies whose pair ratio `rho` exceeds this are merged into one enclosing disc
    /// (dimensionless, in (0, 1)).
    pub merge_rho: f64,
    /// Fixed-point sweeps stop when no coefficient changes the velocity on its own circle by
    /// more than this (dimensionless, relative to the unit uniform flow).
    pub sweep_tolerance: f64,
    /// Cap on Gauss-Seidel sweeps.
    pub max_sweeps: usize,
    /// Distance inside each disc still accepted by the step check, metres (the tests' 1 mm).
    pub check_tolerance_m: f64,
}

impl Default for FieldOptions {
    /// Circle-theorem images; truncation `1e-4`, order at most 24 (so bodies with
    /// `rho > 0.69` are merged: `merge_rho = 0.69`), sweeps to `1e-6` (under a micrometre on a
    /// 0.4 m circle, well below the truncation), at most 1000 sweeps, a 1 mm check tolerance.
    fn default() -> Self {
        FieldOptions {
            model: ExclusionModel::CircleTheorem,
            order_tolerance: 1e-4,
            max_order: 24,
            merge_rho: 0.69,
            sweep_tolerance: 1e-6,
            max_sweeps: 1000,
            check_tolerance_m: 1e-3,
        }
    }
}

/// Why a field could not be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FieldError {
    /// A disc has a non-finite centre or a radius that is not finite and positive.
    #[error("singular agent {index}: invalid disc (centre and radius must be finite, radius > 0)")]
    InvalidDisc {
        /// Index into the discs handed to [`Field::build`].
        index: usize,
    },
    /// The image iteration did not settle.
    #[error("image iteration did not converge: {sweeps} sweeps, last change {residual:e}")]
    NotConverged {
        /// Sweeps performed.
        sweeps: usize,
        /// Largest relative coefficient change of the last sweep (dimensionless).
        residual: f64,
    },
}

/// `f`, `f'` and the disc margin at one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eval {
    /// `f(Z) = phi + j psi`, metres.
    pub f: C64,
    /// `f'(Z)`, dimensionless.
    pub df: C64,
    /// `min_h (|Z - Z_h|^2 - (Delta_h - check_tolerance)^2)`, square metres; negative means the
    /// point is inside some disc by more than the check tolerance. `+inf` with no bodies.
    /// From [`crate::farfield`] it is a lower bound of that (exact for near bodies).
    pub margin_sq: f64,
}

/// One exclusion body after merging, with what the planner needs to know about it.
#[derive(Debug, Clone, PartialEq)]
pub struct Body {
    /// Centre, metres, flow frame.
    pub centre: C64,
    /// Exclusion radius, metres.
    pub radius: f64,
    /// Indices (into the discs given to [`Field::build`]) this body encloses.
    pub members: Vec<usize>,
    /// Multipole order `P_h` used.
    pub order: usize,
    /// `psi` of the streamline that splits at this body's front stagnation point, metres.
    pub dividing_psi: f64,
    /// Upstream stagnation point estimate, metres, flow frame.
    pub front: C64,
}

/// A built potential; see the module docs.
#[derive(Debug, Clone)]
pub struct Field {
    theta: f64,
    rot: C64,
    uniform: f64,
    bodies: Vec<Body>,
    // Hot-loop copies, struct-of-arrays.
    cx: Vec<f64>,
    cy: Vec<f64>,
    check_r2: Vec<f64>,
    offsets: Vec<usize>,
    coeffs: Vec<C64>,
    // Taylor coefficients of each body's background, n = 0..=P_h (for certificate sampling).
    taylor: Vec<C64>,
    sweeps: usize,
    sweep_residual: f64,
    model: ExclusionModel,
    // What it was built from, to recognise an unchanged rebuild.
    discs: Vec<Disc>,
    opts: FieldOptions,
}

impl Field {
    /// Build the field of a team with bulk direction `theta_rad` (radians, world frame) around
    /// `discs` (world frame).
    pub fn build(theta_rad: f64, discs: &[Disc], opts: &FieldOptions) -> Result<Field, FieldError> {
        Self::build_warm(theta_rad, discs, opts, None)
    }

    /// As [`Field::build`], starting the image iteration from `previous`'s coefficients when the
    /// body layout (count and orders) matches; used when the field is rebuilt every tick.
    pub fn build_warm(
        theta_rad: f64,
        discs: &[Disc],
        opts: &FieldOptions,
        previous: Option<&Field>,
    ) -> Result<Field, FieldError> {
        for (index, d) in discs.iter().enumerate() {
            let ok = d.centre.re.is_finite()
                && d.centre.im.is_finite()
                && d.radius.is_finite()
                && d.radius > 0.0;
            if !ok {
                return Err(FieldError::InvalidDisc { index });
            }
        }
        if let Some(prev) = previous {
            // Same direction, same discs, same options: the previous field is the answer.
            if prev.theta == theta_rad && prev.discs == discs && prev.opts == *opts {
                return Ok(prev.clone());
            }
        }
        let rot = C64::from_polar(1.0, -theta_rad);
        let mut bodies: Vec<Body> = discs
            .iter()
            .enumerate()
            .map(|(i, d)| Body {
                centre: d.centre * rot,
                radius: d.radius,
                members: vec![i],
                order: 1,
                dividing_psi: 0.0,
                front: C64::new(0.0, 0.0),
            })
            .collect();
        let uniform = match opts.model {
            ExclusionModel::PaperSummed if !bodies.is_empty() => bodies.len() as f64,
            _ => 1.0,
        };
        if opts.model == ExclusionModel::CircleTheorem {
            merge_close(&mut bodies, opts.merge_rho.clamp(0.05, 0.95));
            let max_order = opts.max_order.clamp(1, MAX_ORDER_LIMIT);
            let tol = opts.order_tolerance.clamp(1e-15, 0.5);
            let rhos = pair_rhos(&bodies);
            for (b, rho) in bodies.iter_mut().zip(rhos) {
                b.order = if rho <= 0.0 {
                    1
                } else {
                    // rho^(P+1) <= tol
                    let p = (tol.ln() / rho.ln()).ceil() as usize;
                    p.saturating_sub(1).clamp(1, max_order)
                };
            }
        }
        let mut offsets = Vec::with_capacity(bodies.len() + 1);
        let mut total = 0;
        for b in &bodies {
            offsets.push(total);
            total += b.order;
        }
        offsets.push(total);
        let mut field = Field {
            theta: theta_rad,
            rot,
            uniform,
            cx: bodies.iter().map(|b| b.centre.re).collect(),
            cy: bodies.iter().map(|b| b.centre.im).collect(),
            check_r2: bodies
                .iter()
                .map(|b| {
                    let r = (b.radius - opts.check_tolerance_m).max(0.0);
                    r * r
                })
                .collect(),
            coeffs: vec![C64::new(0.0, 0.0); total],
            taylor: vec![C64::new(0.0, 0.0); total + bodies.len()],
            offsets,
            bodies,
            sweeps: 0,
            sweep_residual: 0.0,
            model: opts.model,
            discs: discs.to_vec(),
            opts: *opts,
        };
        // Plain doublets first: the exact answer for one body and the start of the iteration.
        for h in 0..field.bodies.len() {
            let r = field.bodies[h].radius;
            let o = field.offsets[h];
            field.coeffs[o] = C64::new(r * r, 0.0);
        }
        if let Some(prev) = previous {
            if prev.model == field.model
                && prev.offsets == field.offsets
                && prev.bodies.len() == field.bodies.len()
            {
                field.coeffs.copy_from_slice(&prev.coeffs);
            }
        }
        if field.model == ExclusionModel::CircleTheorem && field.bodies.len() > 1 {
            field.solve_images(opts)?;
        } else {
            // Taylor data for the certificate and stagnation points, from the fixed coefficients.
            for h in 0..field.bodies.len() {
                let c = field.background(h);
                let t = field.offsets[h] + h;
                field.taylor[t..t + c.len()].copy_from_slice(&c);
            }
        }
        field.finish_bodies();
        Ok(field)
    }

    fn solve_images(&mut self, opts: &FieldOptions) -> Result<(), FieldError> {
        let max_sweeps = opts.max_sweeps.max(1);
        let mut residual = f64::INFINITY;
        for sweep in 1..=max_sweeps {
            residual = 0.0;
            for h in 0..self.bodies.len() {
                let c = self.background(h);
                let r2 = self.bodies[h].radius * self.bodies[h].radius;
                let r = self.bodies[h].radius;
                let o = self.offsets[h];
                debug_assert!(r > 0.0);
                let mut scale = r2;
                let mut rn1 = r2;
                let order = self.bodies[h].order;
                for (cn, old) in c[1..].iter().zip(&mut self.coeffs[o..o + order]) {
                    let new = cn.conj() * scale;
                    // velocity change this term makes on its own circle: |db| / Delta^(n+1)
                    let change = (new - *old).mag() / rn1;
                    residual = f64::max(residual, change);
                    *old = new;
                    scale *= r2;
                    rn1 *= r;
                }
                let t = o + h;
                self.taylor[t..t + c.len()].copy_from_slice(&c);
            }
            self.sweeps = sweep;
            self.sweep_residual = residual;
            if residual <= opts.sweep_tolerance {
                return Ok(());
            }
        }
        Err(FieldError::NotConverged {
            sweeps: max_sweeps,
            residual,
        })
    }

    /// Taylor coefficients `c_{h,0..=P_h}` about `Z_h` of everything but body `h`'s own terms.
    fn background(&self, h: usize) -> Vec<C64> {
        let p = self.bodies[h].order;
        let zh = self.bodies[h].centre;
        let mut c = vec![C64::new(0.0, 0.0); p + 1];
        c[0] = zh * self.uniform;
        if p >= 1 {
            c[1] = C64::new(self.uniform, 0.0);
        }
        for k in 0..self.bodies.len() {
            if k == h {
                continue;
            }
            let d = zh - self.bodies[k].centre;
            let inv = d.inv();
            let o = self.offsets[k];
            // inv^m for the source order m, then inv^(m+n) along n.
            let mut inv_m = inv;
            for m in 1..=self.bodies[k].order {
                let b = self.coeffs[o + m - 1];
                // coefficient of zeta^n in b (zeta + d)^-m: b C(m+n-1, n) (-1)^n d^-(m+n)
                let mut pow = inv_m;
                let mut binom = 1.0f64;
                for (n, cn) in c.iter_mut().enumerate() {
                    if n > 0 {
                        binom *= (m + n - 1) as f64 / n as f64;
                        pow *= -inv;
                    }
                    *cn += b * pow * binom;
                }
                inv_m *= inv;
            }
        }
        c
    }

    fn finish_bodies(&mut self) {
        for h in 0..self.bodies.len() {
            let t = self.offsets[h] + h;
            let c1 = if self.bodies[h].order >= 1 {
                self.taylor[t + 1]
            } else {
                C64::new(self.uniform, 0.0)
            };
            // The flow arrives along conj(c1); the front stagnation point faces it.
            let dir = if c1.mag() > 0.0 {
                c1.conj() / c1.mag()
            } else {
                C64::new(1.0, 0.0)
            };
            let front = self.bodies[h].centre - dir * self.bodies[h].radius;
            self.bodies[h].front = front;
            self.bodies[h].dividing_psi = self.eval(front).f.im;
        }
    }

    /// Bulk direction `theta`, radians, world frame.
    pub fn theta(&self) -> f64 {
        self.theta
    }

    /// Speed of the uniform term (1 except for [`ExclusionModel::PaperSummed`]), dimensionless.
    pub fn uniform_speed(&self) -> f64 {
        self.uniform
    }

    /// The exclusion bodies after merging, flow frame.
    pub fn bodies(&self) -> &[Body] {
        &self.bodies
    }

    /// Which model the coefficients follow.
    pub fn model(&self) -> ExclusionModel {
        self.model
    }

    /// Every body's multipole coefficients `b_{h,1..=P_h}`, body after body, square metres
    /// times metres to the power `n - 1`.
    pub fn coeffs(&self) -> &[C64] {
        &self.coeffs
    }

    /// Body `h`'s coefficients `b_{h,1..=P_h}` (empty if `h` is out of range).
    pub fn body_coeffs(&self, h: usize) -> &[C64] {
        match (self.offsets.get(h), self.offsets.get(h + 1)) {
            (Some(&a), Some(&b)) => &self.coeffs[a..b],
            _ => &[],
        }
    }

    /// Distance inside each disc still accepted by the step check, metres.
    pub fn check_tolerance(&self) -> f64 {
        self.opts.check_tolerance_m
    }

    /// Image-iteration sweeps used (0 when none were needed).
    pub fn sweeps(&self) -> usize {
        self.sweeps
    }

    /// Largest relative coefficient change of the last sweep (dimensionless).
    pub fn sweep_residual(&self) -> f64 {
        self.sweep_residual
    }

    /// World point (metres) to flow frame.
    pub fn to_frame(&self, z: C64) -> C64 {
        z * self.rot
    }

    /// Flow-frame point or vector to world frame.
    pub fn to_world(&self, z: C64) -> C64 {
        z * self.rot.conj()
    }

    /// `f`, `f'` and the disc margin at `z` (flow frame, metres).
    #[inline]
    pub fn eval(&self, z: C64) -> Eval {
        let mut e = self.eval_start(z);
        for h in 0..self.cx.len() {
            self.add_body(h, z, &mut e);
        }
        e
    }

    /// [`Field::eval`] at every point of `zs` into `out` (cleared first), bit-identical to
    /// calling it point by point (the same operations in the same order). Bodies are the outer
    /// loop and the points live in plain `f64` arrays, so the inner loop is straight-line code
    /// the compiler vectorises.
    pub fn eval_many(&self, zs: &[C64], out: &mut Vec<Eval>) {
        let n = zs.len();
        let u0 = self.uniform;
        let xr: Vec<f64> = zs.iter().map(|z| z.re).collect();
        let xi: Vec<f64> = zs.iter().map(|z| z.im).collect();
        let mut fr: Vec<f64> = xr.iter().map(|x| x * u0).collect();
        let mut fi: Vec<f64> = xi.iter().map(|y| y * u0).collect();
        let mut dr = vec![u0; n];
        let mut di = vec![0.0f64; n];
        let mut mg = vec![f64::INFINITY; n];
        let (mut ur, mut ui) = (vec![0.0f64; n], vec![0.0f64; n]);
        let (mut sr, mut si) = (vec![0.0f64; n], vec![0.0f64; n]);
        let (mut tr, mut ti) = (vec![0.0f64; n], vec![0.0f64; n]);
        for h in 0..self.cx.len() {
            let (cx, cy, c2) = (self.cx[h], self.cy[h], self.check_r2[h]);
            let coeffs = &self.coeffs[self.offsets[h]..self.offsets[h + 1]];
            if let [b] = coeffs {
                let (br, bi) = (b.re, b.im);
                for i in 0..n {
                    let dx = xr[i] - cx;
                    let dy = xi[i] - cy;
                    let r2 = dx * dx + dy * dy;
                    mg[i] = mg[i].min(r2 - c2);
                    let (ur, ui) = (dx / r2, -dy / r2);
                    // b u, then (b u) u, as num-complex multiplies.
                    let (pr, pi) = (br * ur - bi * ui, br * ui + bi * ur);
                    fr[i] += pr;
                    fi[i] += pi;
                    dr[i] -= pr * ur - pi * ui;
                    di[i] -= pr * ui + pi * ur;
                }
            } else {
                // Horner across all points at once: coefficient loop outside, points inside.
                for i in 0..n {
                    let dx = xr[i] - cx;
                    let dy = xi[i] - cy;
                    let r2 = dx * dx + dy * dy;
                    mg[i] = mg[i].min(r2 - c2);
                    ur[i] = dx / r2;
                    ui[i] = -dy / r2;
                }
                sr.iter_mut().for_each(|v| *v = 0.0);
                si.iter_mut().for_each(|v| *v = 0.0);
                tr.iter_mut().for_each(|v| *v = 0.0);
                ti.iter_mut().for_each(|v| *v = 0.0);
                for (k, b) in coeffs.iter().enumerate().rev() {
                    let kf = (k + 1) as f64;
                    let (bk_r, bk_i) = (b.re * kf, b.im * kf);
                    for i in 0..n {
                        let (u_r, u_i) = (ur[i], ui[i]);
                        let (ar, ai) = (sr[i] * u_r - si[i] * u_i, sr[i] * u_i + si[i] * u_r);
                        sr[i] = ar + b.re;
                        si[i] = ai + b.im;
                        let (cr, ci) = (tr[i] * u_r - ti[i] * u_i, tr[i] * u_i + ti[i] * u_r);
                        tr[i] = cr + bk_r;
                        ti[i] = ci + bk_i;
                    }
                }
                for i in 0..n {
                    let (u_r, u_i) = (ur[i], ui[i]);
                    fr[i] += sr[i] * u_r - si[i] * u_i;
                    fi[i] += sr[i] * u_i + si[i] * u_r;
                    let (qr, qi) = (tr[i] * u_r - ti[i] * u_i, tr[i] * u_i + ti[i] * u_r);
                    dr[i] -= qr * u_r - qi * u_i;
                    di[i] -= qr * u_i + qi * u_r;
                }
            }
        }
        out.clear();
        out.extend((0..n).map(|i| Eval {
            f: C64::new(fr[i], fi[i]),
            df: C64::new(dr[i], di[i]),
            margin_sq: mg[i],
        }));
    }

    #[inline(always)]
    fn eval_start(&self, z: C64) -> Eval {
        Eval {
            f: z * self.uniform,
            df: C64::new(self.uniform, 0.0),
            margin_sq: f64::INFINITY,
        }
    }

    /// Body `h`'s terms at `z`, accumulated into `e`.
    #[inline(always)]
    pub(crate) fn add_body(&self, h: usize, z: C64, e: &mut Eval) {
        let dx = z.re - self.cx[h];
        let dy = z.im - self.cy[h];
        let r2 = dx * dx + dy * dy;
        e.margin_sq = e.margin_sq.min(r2 - self.check_r2[h]);
        let u = C64::new(dx / r2, -dy / r2);
        let coeffs = &self.coeffs[self.offsets[h]..self.offsets[h + 1]];
        if let [b] = coeffs {
            let bu = b * u;
            e.f += bu;
            e.df -= bu * u;
        } else {
            let mut s = C64::new(0.0, 0.0);
            let mut t = C64::new(0.0, 0.0);
            for (i, b) in coeffs.iter().enumerate().rev() {
                s = s * u + b;
                t = t * u + b * (i + 1) as f64;
            }
            e.f += s * u;
            e.df -= t * u * u;
        }
    }

    /// `f'` on body `h`'s circle at angle `alpha` (radians, flow frame), from its local
    /// expansion: `O(P_h)` instead of `O(sum of orders)`. Exact to the truncation tolerance for
    /// [`ExclusionModel::CircleTheorem`]; for the other models the neglected higher Taylor
    /// terms make it approximate, so use [`Field::eval`] there.
    ///
    /// # Panics
    ///
    /// If `h` is not an index into [`Field::bodies`].
    pub fn df_on_circle(&self, h: usize, alpha: f64) -> C64 {
        let body = &self.bodies[h];
        let zeta = C64::from_polar(body.radius, alpha);
        let t = self.offsets[h] + h;
        let c = &self.taylor[t..t + body.order + 1];
        let mut d = C64::new(0.0, 0.0);
        // background derivative: sum n c_n zeta^(n-1)
        for n in (1..=body.order).rev() {
            d = d * zeta + c[n] * n as f64;
        }
        let u = zeta.inv();
        let coeffs = &self.coeffs[self.offsets[h]..self.offsets[h + 1]];
        let mut s = C64::new(0.0, 0.0);
        for (i, b) in coeffs.iter().enumerate().rev() {
            s = s * u + b * (i + 1) as f64;
        }
        d - s * u * u
    }

    /// Index of the first body whose disc strictly contains `z` (flow frame), if any.
    pub fn containing_body(&self, z: C64) -> Option<usize> {
        self.bodies
            .iter()
            .position(|b| (z - b.centre).norm_sqr() < b.radius * b.radius)
    }

    /// Smallest `|z - Z_h| - Delta_h` over bodies, metres (`+inf` with none).
    pub fn clearance(&self, z: C64) -> f64 {
        self.bodies
            .iter()
            .map(|b| (z - b.centre).mag() - b.radius)
            .fold(f64::INFINITY, f64::min)
    }

    /// [`Field::clearance`] if it is below `limit` metres, else `None`; cheaper, since only
    /// bodies within `radius + limit` need a square root.
    pub fn clearance_below(&self, z: C64, limit: f64) -> Option<f64> {
        let mut best: Option<f64> = None;
        for b in &self.bodies {
            // A hair wider than needed, so rounding never hides a body the exact test keeps.
            let reach = (b.radius + limit) * (1.0 + 1e-12);
            let d2 = (z - b.centre).norm_sqr();
            if reach > 0.0 && d2 <= reach * reach {
                let c = d2.sqrt() - b.radius;
                best = Some(best.map_or(c, |x| x.min(c)));
            } else if reach <= 0.0 {
                // limit below -radius: nothing can be that deep; keep scanning others.
                continue;
            }
        }
        best.filter(|c| *c < limit)
    }

    /// Smallest distance from the segment `a`-`b` (flow frame) to any disc, metres (negative
    /// when the segment enters a disc).
    pub fn segment_clearance(&self, a: C64, b: C64) -> f64 {
        self.bodies
            .iter()
            .map(|body| segment_point_distance(a, b, body.centre) - body.radius)
            .fold(f64::INFINITY, f64::min)
    }
}

/// Distance from point `p` to segment `a`-`b`, metres.
pub fn segment_point_distance(a: C64, b: C64, p: C64) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_sqr();
    if len2 == 0.0 {
        return (p - a).mag();
    }
    let t = (((p - a) * ab.conj()).re / len2).clamp(0.0, 1.0);
    (a + ab * t - p).mag()
}

/// For each body, the worst `rho = Delta_h / |Z_h - limit point|` over its neighbours (0 alone).
fn pair_rhos(bodies: &[Body]) -> Vec<f64> {
    let mut out = vec![0.0f64; bodies.len()];
    for h in 0..bodies.len() {
        for k in 0..bodies.len() {
            if h != k {
                out[h] = out[h].max(pair_rho(&bodies[h], &bodies[k]));
            }
        }
    }
    out
}

/// `rho` of body `a` with respect to body `b`: `a.radius` over the distance from `a`'s centre
/// to the limit point of the pair inside `b` (the images' accumulation point). `>= 1` when the
/// discs touch or overlap.
fn pair_rho(a: &Body, b: &Body) -> f64 {
    let d = (a.centre - b.centre).mag();
    let (ra, rb) = (a.radius, b.radius);
    if d <= ra + rb {
        return f64::INFINITY;
    }
    // Limit points lie on the centre line at x0 +- sqrt(t) from a's centre, where x0 is the
    // radical axis and t its power with respect to a's circle.
    let x0 = (d * d + ra * ra - rb * rb) / (2.0 * d);
    let t = (x0 * x0 - ra * ra).max(0.0);
    ra / (x0 + t.sqrt())
}

/// Merge pairs whose series would need too many terms into their enclosing disc, until none
/// is left; deterministic (lowest index pair first).
fn merge_close(bodies: &mut Vec<Body>, merge_rho: f64) {
    loop {
        let mut found = None;
        'outer: for h in 0..bodies.len() {
            for k in h + 1..bodies.len() {
                let r = pair_rho(&bodies[h], &bodies[k]).max(pair_rho(&bodies[k], &bodies[h]));
                if r > merge_rho {
                    found = Some((h, k));
                    break 'outer;
                }
            }
        }
        let Some((h, k)) = found else { return };
        let (a, b) = (bodies[h].clone(), bodies[k].clone());
        let d = (b.centre - a.centre).mag();
        let merged = if d + b.radius <= a.radius {
            a.clone()
        } else if d + a.radius <= b.radius {
            b.clone()
        } else {
            let radius = (d + a.radius + b.radius) / 2.0;
            let dir = (b.centre - a.centre) / d;
            Body {
                centre: a.centre + dir * (radius - a.radius),
                radius,
                ..a.clone()
            }
        };
        let mut members = a.members;
        members.extend(b.members);
        members.sort_unstable();
        bodies[h] = Body { members, ..merged };
        bodies.remove(k);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(x: f64, y: f64) -> Disc {
        Disc {
            centre: C64::new(x, y),
            radius: 0.4,
        }
    }

    #[test]
    fn derivative_matches_finite_differences() {
        let discs = [disc(0.0, 0.0), disc(1.0, 0.5), disc(-0.5, 1.2)];
        for model in [
            ExclusionModel::CircleTheorem,
            ExclusionModel::Superposition,
            ExclusionModel::PaperSummed,
        ] {
            let opts = FieldOptions {
                model,
                ..FieldOptions::default()
            };
            let field = Field::build(0.3, &discs, &opts).unwrap();
            let h = 1e-6;
            for z in [C64::new(-1.3, 0.2), C64::new(0.5, -0.6), C64::new(0.4, 0.9)] {
                let d = field.eval(z).df;
                let fd_re = (field.eval(z + h).f - field.eval(z - h).f) / (2.0 * h);
                let fd_im = (field.eval(z + C64::new(0.0, h)).f
                    - field.eval(z - C64::new(0.0, h)).f)
                    / C64::new(0.0, 2.0 * h);
                assert!((d - fd_re).mag() < 1e-6, "{model:?} {z}: {d} vs {fd_re}");
                // Cauchy-Riemann: the derivative is the same in every direction.
                assert!((d - fd_im).mag() < 1e-6, "{model:?} {z}: {d} vs {fd_im}");
            }
        }
    }

    #[test]
    fn batch_evaluation_is_bit_identical() {
        let discs = [
            disc(0.0, 0.0),
            disc(1.0, 0.5),
            disc(-0.5, 1.2),
            disc(3.0, -1.0),
        ];
        let field = Field::build(0.3, &discs, &FieldOptions::default()).unwrap();
        let zs: Vec<C64> = (0..37)
            .map(|k| C64::new(-3.0 + 0.17 * k as f64, (k as f64 * 0.7).sin() * 2.0))
            .collect();
        let mut out = Vec::new();
        field.eval_many(&zs, &mut out);
        for (z, e) in zs.iter().zip(&out) {
            let one = field.eval(*z);
            assert_eq!(one.f.re.to_bits(), e.f.re.to_bits());
            assert_eq!(one.f.im.to_bits(), e.f.im.to_bits());
            assert_eq!(one.df.re.to_bits(), e.df.re.to_bits());
            assert_eq!(one.df.im.to_bits(), e.df.im.to_bits());
            assert_eq!(one.margin_sq.to_bits(), e.margin_sq.to_bits());
        }
    }

    #[test]
    fn single_body_is_the_classical_cylinder() {
        let field = Field::build(0.0, &[disc(0.0, 0.0)], &FieldOptions::default()).unwrap();
        assert_eq!(field.bodies()[0].order, 1);
        for k in 0..16 {
            let z = C64::from_polar(0.4, k as f64 * 0.4);
            assert!(field.eval(z).f.im.abs() < 1e-12, "psi = 0 on the circle");
            // |f'| = 2 |sin alpha| on the circle, 2 at the shoulders.
            let df = field.df_on_circle(0, k as f64 * 0.4).mag();
            assert!((df - 2.0 * (k as f64 * 0.4).sin().abs()).abs() < 1e-12);
        }
        assert!((field.bodies()[0].front - C64::new(-0.4, 0.0)).mag() < 1e-12);
    }

    #[test]
    fn images_make_every_circle_a_streamline() {
        for discs in [
            vec![disc(0.0, 0.0), disc(0.0, 0.9)],
            vec![disc(0.0, 0.0), disc(1.0, 0.5)],
            vec![disc(0.0, 0.0), disc(2.0, 0.0), disc(1.0, 1.0)],
        ] {
            let field = Field::build(0.2, &discs, &FieldOptions::default()).unwrap();
            assert_eq!(field.bodies().len(), discs.len(), "nothing merged");
            for b in field.bodies() {
                let psis: Vec<f64> = (0..64)
                    .map(|k| {
                        let z = b.centre + C64::from_polar(b.radius, k as f64 * 0.0982);
                        field.eval(z).f.im
                    })
                    .collect();
                let spread = psis.iter().cloned().fold(f64::MIN, f64::max)
                    - psis.iter().cloned().fold(f64::MAX, f64::min);
                assert!(spread < 2e-4, "psi varies by {spread} m on a circle");
            }
            // The local expansion agrees with direct evaluation on the circles.
            for (h, b) in field.bodies().iter().enumerate() {
                for k in 0..8 {
                    let a = k as f64 * 0.785;
                    let direct = field.eval(b.centre + C64::from_polar(b.radius, a)).df;
                    assert!((direct - field.df_on_circle(h, a)).mag() < 1e-3);
                }
            }
        }
    }

    #[test]
    fn superposition_does_not_keep_circles() {
        let opts = FieldOptions {
            model: ExclusionModel::Superposition,
            ..FieldOptions::default()
        };
        let field = Field::build(0.0, &[disc(0.0, 0.0), disc(0.0, 0.9)], &opts).unwrap();
        let b = &field.bodies()[0];
        let psis: Vec<f64> = (0..64)
            .map(|k| {
                let z = b.centre + C64::from_polar(b.radius, k as f64 * 0.0982);
                field.eval(z).f.im
            })
            .collect();
        let spread = psis.iter().cloned().fold(f64::MIN, f64::max)
            - psis.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread > 1e-2, "plain doublets distort the circle: {spread}");
    }

    #[test]
    fn small_discs_in_a_row_converge() {
        // Three 0.2 m discs 0.5 m apart and a 0.4 m one (a TVNC end game).
        let d = [
            Disc {
                centre: C64::new(1.8203, -0.4332),
                radius: 0.2,
            },
            Disc {
                centre: C64::new(1.6839, 0.0502),
                radius: 0.2,
            },
            Disc {
                centre: C64::new(1.7493, 0.4775),
                radius: 0.2,
            },
            Disc {
                centre: C64::new(0.0, 0.3),
                radius: 0.4,
            },
        ];
        let field = Field::build(-0.3, &d, &FieldOptions::default()).unwrap();
        assert!(field.sweeps() < 200, "{} sweeps", field.sweeps());
    }

    #[test]
    fn clearance_below_agrees_with_clearance() {
        let field = Field::build(
            0.0,
            &[disc(0.0, 0.0), disc(2.0, 0.0)],
            &FieldOptions::default(),
        )
        .unwrap();
        for z in [
            C64::new(0.5, 0.0),
            C64::new(1.0, 0.3),
            C64::new(0.1, 0.1),
            C64::new(5.0, 5.0),
        ] {
            let c = field.clearance(z);
            for limit in [0.0, 0.1, 0.5, 2.0] {
                let got = field.clearance_below(z, limit);
                if c < limit {
                    assert!(
                        (got.expect("below") - c).abs() < 1e-15,
                        "{z} {limit} {c} {got:?}"
                    );
                } else {
                    assert_eq!(got, None, "{z} {limit}");
                }
            }
        }
    }

    #[test]
    fn touching_discs_are_merged_into_an_enclosing_disc() {
        let field = Field::build(
            0.0,
            &[disc(0.0, 0.0), disc(0.7, 0.0)],
            &FieldOptions::default(),
        )
        .unwrap();
        assert_eq!(field.bodies().len(), 1);
        let b = &field.bodies()[0];
        assert_eq!(b.members, vec![0, 1]);
        assert!((b.radius - 0.75).abs() < 1e-12);
        assert!((b.centre - C64::new(0.35, 0.0)).mag() < 1e-12);
    }

    #[test]
    fn invalid_discs_are_rejected() {
        let bad = Disc {
            centre: C64::new(f64::NAN, 0.0),
            radius: 0.4,
        };
        assert_eq!(
            Field::build(0.0, &[disc(0.0, 0.0), bad], &FieldOptions::default()).unwrap_err(),
            FieldError::InvalidDisc { index: 1 }
        );
        let zero = Disc {
            centre: C64::new(0.0, 0.0),
            radius: 0.0,
        };
        assert!(Field::build(0.0, &[zero], &FieldOptions::default()).is_err());
    }

    #[test]
    fn frame_rotation_round_trips() {
        let field = Field::build(1.1, &[disc(1.0, 2.0)], &FieldOptions::default()).unwrap();
        let z = C64::new(0.3, -0.7);
        assert!((field.to_world(field.to_frame(z)) - z).mag() < 1e-15);
        // The body sits where the disc is, seen in the rotated frame.
        assert!((field.to_world(field.bodies()[0].centre) - C64::new(1.0, 2.0)).mag() < 1e-12);
    }
}
