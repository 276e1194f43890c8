//! Structured grid of one channel: transfinite interpolation, then the Thompson-Thames-Mastin
//! (Winslow) equations (the paper's Eq. `eq2`),
//! `a X_phiphi - 2 b X_phipsi + c X_psipsi = 0` and the same for `Y`, with
//! `a = X_psi^2 + Y_psi^2`, `b = X_phi X_psi + Y_phi Y_psi`, `c = X_phi^2 + Y_phi^2`.
//!
//! Discretisation: second-order central differences on the uniform `(phi, psi)` grid, boundary
//! nodes fixed (Dirichlet, [`super::channels`]). The coefficients `a, b, c` at a node use only its
//! neighbours, so one node's equation is linear in its own position: a Gauss-Seidel step solves it
//! exactly with the neighbours frozen.
//!
//! Solvers ([`Solver`]):
//! - `Sor`: red-black nonlinear SOR from the transfinite grid. Simple, slow on fine grids.
//! - `Multigrid` (default): full-approximation-scheme (FAS) multigrid with red-black
//!   (over-relaxed) Gauss-Seidel smoothing, full-weighting restriction and bilinear prolongation, started by full
//!   multigrid (FMG): the coarsest grid is solved first and each finer grid starts from its own
//!   transfinite grid plus the interpolated coarse correction. Levels halve the cell counts while
//!   both are even, so sizes `k 2^L + 1` get `L` coarse levels; other sizes run on one level
//!   (then it is plain Gauss-Seidel, and the tolerance may need many iterations). A V(2,2) cycle
//!   cuts the error about tenfold on smooth boundaries; the boundary steps of the paper's
//!   rectangles (the channel boundary jumps over one node spacing) slow that to about threefold,
//!   so the paper's arena needs 12 to 16 cycles per channel at 201 x 41 nodes. Deeper steps (a
//!   block filling most of a channel's height) can stall it: then the solve restarts once in a
//!   safer mode (see [`MeshReport::attempts`]).
//!
//! Convergence: an *iteration* is one SOR sweep or one multigrid V-cycle on the finest grid; the
//! solver stops when the largest node displacement of an iteration (metres, Euclidean) is at most
//! [`MeshOptions::tolerance_m`]. For multigrid this is the displacement over the whole cycle, a
//! stricter test than one sweep's. The residual reported is the largest Jacobi correction of the
//! discrete equations (the equation residual divided by its diagonal coefficient), in metres.

use super::SoleError;
use super::channels::ChannelBounds;

/// How the grid equations are solved.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Solver {
    /// Nonlinear successive over-relaxation, red-black order.
    Sor {
        /// Relaxation factor, in `(0, 2)`.
        omega: f64,
    },
    /// FAS multigrid V-cycles after a full-multigrid start.
    Multigrid {
        /// Gauss-Seidel sweeps before each coarse-grid correction.
        pre_sweeps: usize,
        /// Gauss-Seidel sweeps after each coarse-grid correction.
        post_sweeps: usize,
        /// Cap on the Gauss-Seidel sweeps of each coarsest-grid solve.
        coarsest_sweeps: usize,
        /// Relaxation factor of the smoothing sweeps, in `(0, 2)`; 1 is plain Gauss-Seidel.
        smoother_omega: f64,
    },
}

impl Default for Solver {
    /// Multigrid with two pre- and two post-smoothing sweeps, at most 20 sweeps on the coarsest
    /// grid (more buys nothing: the coarse problem only needs to be solved roughly), smoothing
    /// over-relaxed by 1.25. On the paper's arena the over-relaxation cuts the work by a
    /// quarter (the slow modes sit at the boundary steps, not at the high frequencies plain
    /// Gauss-Seidel damps best); from about 1.5 up the 401 x 81 grid diverges.
    fn default() -> Self {
        Solver::Multigrid {
            pre_sweeps: 2,
            post_sweeps: 2,
            coarsest_sweeps: 20,
            smoother_omega: 1.25,
        }
    }
}

/// Grid size and solver options, shared by every channel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeshOptions {
    /// Nodes along `phi` (the paper's `p`), at least 3.
    pub nodes_phi: usize,
    /// Nodes along `psi` (the paper's `n_j`, the same for every channel), at least 3.
    pub nodes_psi: usize,
    /// Stop when an iteration moves no node further than this, metres.
    pub tolerance_m: f64,
    /// Iteration cap (SOR sweeps or multigrid cycles); beyond it, `NotConverged`.
    pub max_iterations: usize,
    /// Solver.
    pub solver: Solver,
}

impl Default for MeshOptions {
    /// 201 x 41 nodes per channel, 1e-9 m, at most 100 iterations, multigrid.
    fn default() -> Self {
        MeshOptions {
            nodes_phi: 201,
            nodes_psi: 41,
            tolerance_m: 1e-9,
            max_iterations: 100,
            solver: Solver::default(),
        }
    }
}

/// Largest accepted node count per channel (memory guard against absurd options).
pub const MAX_NODES_PER_CHANNEL: usize = 1_000_000;

impl MeshOptions {
    pub(crate) fn validate(&self) -> Result<(), SoleError> {
        if self.nodes_phi < 3 || self.nodes_psi < 3 {
            return Err(SoleError::InvalidOptions(
                "a grid needs at least 3 x 3 nodes",
            ));
        }
        if self.nodes_phi.saturating_mul(self.nodes_psi) > MAX_NODES_PER_CHANNEL {
            return Err(SoleError::InvalidOptions("too many grid nodes"));
        }
        if !(self.tolerance_m.is_finite() && self.tolerance_m > 0.0) {
            return Err(SoleError::InvalidOptions("tolerance must be positive"));
        }
        if self.max_iterations == 0 {
            return Err(SoleError::InvalidOptions(
                "max_iterations must be at least 1",
            ));
        }
        match self.solver {
            Solver::Sor { omega } if !(omega > 0.0 && omega < 2.0) => {
                Err(SoleError::InvalidOptions("SOR omega must be in (0, 2)"))
            }
            Solver::Multigrid {
                pre_sweeps,
                post_sweeps,
                coarsest_sweeps,
                ..
            } if pre_sweeps + post_sweeps == 0 || coarsest_sweeps == 0 => Err(
                SoleError::InvalidOptions("multigrid needs smoothing and coarsest sweeps"),
            ),
            Solver::Multigrid { smoother_omega, .. }
                if !(smoother_omega > 0.0 && smoother_omega < 2.0) =>
            {
                Err(SoleError::InvalidOptions(
                    "smoother omega must be in (0, 2)",
                ))
            }
            _ => Ok(()),
        }
    }
}

/// One iteration of the solver, finest grid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IterationRecord {
    /// Largest node displacement of the iteration, metres.
    pub max_update_m: f64,
    /// Largest Jacobi correction of the discrete equations, metres: after the sweep (SOR), or
    /// the one a V-cycle computes after pre-smoothing for its coarse-grid correction
    /// (multigrid; recomputing it after the cycle would cost a sixth more time).
    pub residual_m: f64,
}

/// How a channel's grid was solved.
#[derive(Clone, Debug, PartialEq)]
pub struct MeshReport {
    /// Iterations on the finest grid (SOR sweeps or V-cycles), FMG start excluded.
    pub iterations: usize,
    /// Smoothing sweeps done on the finest grid, FMG start included.
    pub fine_sweeps: usize,
    /// All sweeps on all levels, in finest-grid sweep equivalents (each level's sweeps weighted
    /// by its node count over the finest grid's).
    pub work_units: f64,
    /// Multigrid levels used (1 = no coarsening).
    pub levels: usize,
    /// Solve attempts: 2 when a stalled multigrid solve was restarted in its safer mode (then
    /// `iterations` and `history` are the second attempt's; sweeps and work count both).
    pub attempts: usize,
    /// One record per iteration.
    pub history: Vec<IterationRecord>,
    /// Largest node displacement of the last iteration, metres.
    pub max_update_m: f64,
    /// Largest Jacobi correction of the final grid, metres.
    pub residual_m: f64,
    /// Smallest cell Jacobian of the final grid (bilinear cells, at their corners), dimensionless.
    pub min_jacobian: f64,
}

/// A structured grid: node `(i, k)` is the image of `(phi_min + i dphi, psi_min + k dpsi)`, channel
/// frame, stored at index `k * nodes_phi + i`.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    /// Nodes along `phi`.
    pub nodes_phi: usize,
    /// Nodes along `psi`.
    pub nodes_psi: usize,
    /// `phi` of the first column, metres.
    pub phi_min_m: f64,
    /// `phi` spacing, metres.
    pub dphi_m: f64,
    /// `psi` of the first row, metres.
    pub psi_min_m: f64,
    /// `psi` spacing, metres.
    pub dpsi_m: f64,
    /// Node X, metres, channel frame.
    pub x: Vec<f64>,
    /// Node Y, metres, channel frame.
    pub y: Vec<f64>,
}

/// One multigrid level (or the only grid for SOR).
struct Level {
    p: usize,
    n: usize,
    hphi: f64,
    hpsi: f64,
    x: Vec<f64>,
    y: Vec<f64>,
    /// FAS right-hand side (zero on the finest level).
    fx: Vec<f64>,
    fy: Vec<f64>,
    /// Scratch: the residual `f - N(u)`.
    sx: Vec<f64>,
    sy: Vec<f64>,
    /// On a coarse level: the injected fine solution the correction is measured from.
    x0: Vec<f64>,
    y0: Vec<f64>,
    sweeps: usize,
}

impl Level {
    fn new(p: usize, n: usize, hphi: f64, hpsi: f64) -> Self {
        let z = vec![0.0; p * n];
        Level {
            p,
            n,
            hphi,
            hpsi,
            x: z.clone(),
            y: z.clone(),
            fx: z.clone(),
            fy: z.clone(),
            sx: z.clone(),
            sy: z.clone(),
            x0: z.clone(),
            y0: z,
            sweeps: 0,
        }
    }

    /// Coons patch from the boundary nodes already in `x`, `y`.
    fn transfinite(&mut self) {
        let (p, n) = (self.p, self.n);
        for v in [&mut self.x, &mut self.y] {
            let c00 = v[0];
            let c10 = v[p - 1];
            let c01 = v[(n - 1) * p];
            let c11 = v[(n - 1) * p + p - 1];
            for k in 1..n - 1 {
                let t = k as f64 / (n - 1) as f64;
                let l = v[k * p];
                let r = v[k * p + p - 1];
                for i in 1..p - 1 {
                    let s = i as f64 / (p - 1) as f64;
                    let b = v[i];
                    let tp = v[(n - 1) * p + i];
                    v[k * p + i] = (1.0 - t) * b + t * tp + (1.0 - s) * l + s * r
                        - ((1.0 - s) * (1.0 - t) * c00
                            + s * (1.0 - t) * c10
                            + (1.0 - s) * t * c01
                            + s * t * c11);
                }
            }
        }
    }

    /// Scale shared by the stencil coefficients: `1 / (4 hphi^2 hpsi^2)`.
    fn scale(&self) -> f64 {
        1.0 / (4.0 * self.hphi * self.hphi * self.hpsi * self.hpsi)
    }

    /// One red-black Gauss-Seidel / SOR sweep (nodes with `i + k` even first, then odd);
    /// returns the largest node displacement, metres. Within a colour the nodes of a row do not
    /// depend on each other, which keeps the processor's pipelines full, and red-black ordering
    /// smooths well for multigrid.
    fn sweep(&mut self, omega: f64) -> f64 {
        let (p, n) = (self.p, self.n);
        let s = self.scale();
        let Level { x, y, fx, fy, .. } = self;
        let mut max2: f64 = 0.0;
        for colour in 0..2 {
            for k in 1..n - 1 {
                let (xb, xc, xa) = rows3(x, k, p);
                let (yb, yc, ya) = rows3(y, k, p);
                let (fxr, fyr) = (&fx[k * p..(k + 1) * p], &fy[k * p..(k + 1) * p]);
                let mut i = 1 + (1 + k + colour) % 2;
                while i < p - 1 {
                    let (dxe, dye) = (xc[i + 1] - xc[i - 1], yc[i + 1] - yc[i - 1]);
                    let (dxn, dyn_) = (xa[i] - xb[i], ya[i] - yb[i]);
                    let ca = s * (dxn * dxn + dyn_ * dyn_);
                    let cc = s * (dxe * dxe + dye * dye);
                    let cb = 0.5 * s * (dxe * dxn + dye * dyn_);
                    let crx = xa[i + 1] - xb[i + 1] - xa[i - 1] + xb[i - 1];
                    let cry = ya[i + 1] - yb[i + 1] - ya[i - 1] + yb[i - 1];
                    let diag = 2.0 * (ca + cc);
                    // Coincident neighbours leave nothing to solve for here this sweep.
                    if diag > 0.0 {
                        let inv = 1.0 / diag;
                        let sx = ca * (xc[i + 1] + xc[i - 1]) + cc * (xa[i] + xb[i]);
                        let sy = ca * (yc[i + 1] + yc[i - 1]) + cc * (ya[i] + yb[i]);
                        let nx = (sx - cb * crx - fxr[i]) * inv;
                        let ny = (sy - cb * cry - fyr[i]) * inv;
                        let (dx, dy) = (omega * (nx - xc[i]), omega * (ny - yc[i]));
                        xc[i] += dx;
                        yc[i] += dy;
                        let d2 = dx * dx + dy * dy;
                        if !(d2 <= max2) {
                            max2 = d2;
                        }
                    }
                    i += 2;
                }
            }
        }
        self.sweeps += 1;
        max2.sqrt()
    }

    /// `f - N(u)` into `sx`, `sy` (zero on the boundary); returns the largest Jacobi correction,
    /// metres (NaN if any node is not finite).
    fn residual(&mut self) -> f64 {
        let (p, n) = (self.p, self.n);
        let s = self.scale();
        let (x, y) = (&self.x, &self.y);
        let mut worst: f64 = 0.0;
        let mut bad = false;
        for k in 1..n - 1 {
            for i in 1..p - 1 {
                let j = k * p + i;
                let (xe, xw, xn, xs) = (x[j + 1], x[j - 1], x[j + p], x[j - p]);
                let (ye, yw, yn, ys) = (y[j + 1], y[j - 1], y[j + p], y[j - p]);
                let (dxe, dye) = (xe - xw, ye - yw);
                let (dxn, dyn_) = (xn - xs, yn - ys);
                let ca = s * (dxn * dxn + dyn_ * dyn_);
                let cc = s * (dxe * dxe + dye * dye);
                let cb = 0.5 * s * (dxe * dxn + dye * dyn_);
                let crx = x[j + p + 1] - x[j - p + 1] - x[j + p - 1] + x[j - p - 1];
                let cry = y[j + p + 1] - y[j - p + 1] - y[j + p - 1] + y[j - p - 1];
                let diag = 2.0 * (ca + cc);
                let opx = ca * (xe + xw) + cc * (xn + xs) - cb * crx - diag * x[j];
                let opy = ca * (ye + yw) + cc * (yn + ys) - cb * cry - diag * y[j];
                let (rx, ry) = (self.fx[j] - opx, self.fy[j] - opy);
                self.sx[j] = rx;
                self.sy[j] = ry;
                if diag > 0.0 {
                    let c = (rx * rx + ry * ry).sqrt() / diag;
                    bad |= !c.is_finite();
                    worst = worst.max(c);
                } else {
                    bad |= rx != 0.0 || ry != 0.0 || !rx.is_finite() || !ry.is_finite();
                }
            }
        }
        if bad { f64::NAN } else { worst }
    }

    /// `N(u)` at the interior nodes into `fx`, `fy` plus what is already there (`f += N(u)`).
    fn add_operator_to_rhs(&mut self) {
        let (p, n) = (self.p, self.n);
        let s = self.scale();
        let (x, y) = (&self.x, &self.y);
        for k in 1..n - 1 {
            for i in 1..p - 1 {
                let j = k * p + i;
                let (xe, xw, xn, xs) = (x[j + 1], x[j - 1], x[j + p], x[j - p]);
                let (ye, yw, yn, ys) = (y[j + 1], y[j - 1], y[j + p], y[j - p]);
                let (dxe, dye) = (xe - xw, ye - yw);
                let (dxn, dyn_) = (xn - xs, yn - ys);
                let ca = s * (dxn * dxn + dyn_ * dyn_);
                let cc = s * (dxe * dxe + dye * dye);
                let cb = 0.5 * s * (dxe * dxn + dye * dyn_);
                let crx = x[j + p + 1] - x[j - p + 1] - x[j + p - 1] + x[j - p - 1];
                let cry = y[j + p + 1] - y[j - p + 1] - y[j + p - 1] + y[j - p - 1];
                let diag = 2.0 * (ca + cc);
                self.fx[j] += ca * (xe + xw) + cc * (xn + xs) - cb * crx - diag * x[j];
                self.fy[j] += ca * (ye + yw) + cc * (yn + ys) - cb * cry - diag * y[j];
            }
        }
    }
}

/// Rows `k - 1` (read), `k` (write) and `k + 1` (read) of a row-major grid `p` wide.
fn rows3(v: &mut [f64], k: usize, p: usize) -> (&[f64], &mut [f64], &[f64]) {
    let (lo, hi) = v.split_at_mut(k * p);
    let (cur, above) = hi.split_at_mut(p);
    (&lo[(k - 1) * p..], cur, &above[..p])
}

/// Full-weighting restriction of the fine residual (`fine.sx`, `fine.sy`) into `coarse.fx`,
/// `coarse.fy` (interior nodes; boundary zero).
fn restrict_residual(fine: &Level, coarse: &mut Level) {
    let pf = fine.p;
    for (src, dst) in [(&fine.sx, &mut coarse.fx), (&fine.sy, &mut coarse.fy)] {
        dst.iter_mut().for_each(|v| *v = 0.0);
        for kc in 1..coarse.n - 1 {
            for ic in 1..coarse.p - 1 {
                let j = 2 * kc * pf + 2 * ic;
                let v = 4.0 * src[j]
                    + 2.0 * (src[j + 1] + src[j - 1] + src[j + pf] + src[j - pf])
                    + src[j + pf + 1]
                    + src[j + pf - 1]
                    + src[j - pf + 1]
                    + src[j - pf - 1];
                dst[kc * coarse.p + ic] = v / 16.0;
            }
        }
    }
}

/// Injection of the fine solution into the coarse grid (all nodes, so boundaries match).
fn inject(fine: &Level, coarse: &mut Level) {
    let pf = fine.p;
    for kc in 0..coarse.n {
        for ic in 0..coarse.p {
            let j = 2 * kc * pf + 2 * ic;
            coarse.x[kc * coarse.p + ic] = fine.x[j];
            coarse.y[kc * coarse.p + ic] = fine.y[j];
        }
    }
}

/// Adds the bilinear interpolation of the coarse correction `(cx, cy)` (zero on the boundary) to
/// the fine interior nodes.
fn prolong_add(cx: &[f64], cy: &[f64], pc: usize, fine: &mut Level) {
    let (pf, nf) = (fine.p, fine.n);
    for (c, f) in [(cx, &mut fine.x), (cy, &mut fine.y)] {
        for k in 1..nf - 1 {
            let (k0, k1) = (k / 2, k.div_ceil(2));
            for i in 1..pf - 1 {
                let (i0, i1) = (i / 2, i.div_ceil(2));
                let v =
                    0.25 * (c[k0 * pc + i0] + c[k0 * pc + i1] + c[k1 * pc + i0] + c[k1 * pc + i1]);
                f[k * pf + i] += v;
            }
        }
    }
}

/// The coarse correction `u_c - u_c0` (current coarse solution minus the stored restriction).
fn coarse_correction(coarse: &Level) -> (Vec<f64>, Vec<f64>) {
    let cx = coarse
        .x
        .iter()
        .zip(&coarse.x0)
        .map(|(a, b)| a - b)
        .collect();
    let cy = coarse
        .y
        .iter()
        .zip(&coarse.y0)
        .map(|(a, b)| a - b)
        .collect();
    (cx, cy)
}

struct MgParams {
    pre: usize,
    post: usize,
    coarsest: usize,
    coarsest_tol: f64,
    omega: f64,
    /// Radius (coarse nodes) around boundary steps where coarse corrections are dropped; 0: none.
    mask: usize,
}

fn solve_coarsest(level: &mut Level, mg: &MgParams) {
    for _ in 0..mg.coarsest {
        let u = level.sweep(mg.omega);
        if !(u > mg.coarsest_tol) {
            break;
        }
    }
}

/// One FAS V-cycle from `levels[0]` down. Returns the finest
/// level's largest Jacobi correction after pre-smoothing (`None` on a single level).
fn v_cycle(levels: &mut [Level], mg: &MgParams) -> Option<f64> {
    let (fine, rest) = levels.split_first_mut()?;
    let Some(coarse) = rest.first_mut() else {
        solve_coarsest(fine, mg);
        return None;
    };
    for _ in 0..mg.pre {
        fine.sweep(mg.omega);
    }
    let r = fine.residual();
    restrict_residual(fine, coarse);
    inject(fine, coarse);
    coarse.add_operator_to_rhs();
    // Remember the restricted solution to form the correction afterwards.
    coarse.x0.copy_from_slice(&coarse.x);
    coarse.y0.copy_from_slice(&coarse.y);
    v_cycle(rest, mg);
    let coarse = rest.first()?;
    let (mut cx, mut cy) = coarse_correction(coarse);
    if mg.mask > 0 {
        mask_steps(coarse, mg.mask, &mut cx, &mut cy);
    }
    prolong_add(&cx, &cy, coarse.p, fine);
    for _ in 0..mg.post {
        fine.sweep(mg.omega);
    }
    Some(r)
}

/// Zeroes the coarse correction within `r` coarse nodes (columns either side, rows inward) of
/// every steep step (slope above 1) of the bottom and top boundaries.
fn mask_steps(c: &Level, r: usize, cx: &mut [f64], cy: &mut [f64]) {
    let (p, n) = (c.p, c.n);
    let reach = r.min(n - 1);
    for bottom in [true, false] {
        let row = if bottom { 0 } else { n - 1 };
        for i in 0..p - 1 {
            let dy = c.y[row * p + i + 1] - c.y[row * p + i];
            if dy.abs() > c.hphi {
                for dk in 0..=reach {
                    let k = if bottom { dk } else { n - 1 - dk };
                    for ii in i.saturating_sub(r)..=(i + 1 + r).min(p - 1) {
                        cx[k * p + ii] = 0.0;
                        cy[k * p + ii] = 0.0;
                    }
                }
            }
        }
    }
}

/// The grid hierarchy of one channel: the finest level from the channel's boundary, then coarse
/// levels (multigrid only) from injected boundaries; every level starts transfinite.
fn build_levels(bounds: &ChannelBounds, opts: &MeshOptions, coarsen: bool) -> Vec<Level> {
    let (p, n) = (opts.nodes_phi, opts.nodes_psi);
    let x_min = bounds.x[0];
    let hphi = (bounds.x[p - 1] - x_min) / (p - 1) as f64;
    let hpsi = (bounds.psi_max - bounds.psi_min) / (n - 1) as f64;
    let mut finest = Level::new(p, n, hphi, hpsi);
    for k in 0..n {
        for i in 0..p {
            if k == 0 || k == n - 1 || i == 0 || i == p - 1 {
                let q = bounds.boundary_node(i, k, n);
                finest.x[k * p + i] = q.x;
                finest.y[k * p + i] = q.y;
            }
        }
    }
    finest.transfinite();
    let mut levels = vec![finest];
    while let Some(last) = levels.last() {
        let (pf, nf) = (last.p, last.n);
        if !coarsen
            || (pf - 1) % 2 != 0
            || (nf - 1) % 2 != 0
            || (pf - 1) / 2 < 2
            || (nf - 1) / 2 < 2
        {
            break;
        }
        let mut c = Level::new(
            (pf - 1) / 2 + 1,
            (nf - 1) / 2 + 1,
            2.0 * last.hphi,
            2.0 * last.hpsi,
        );
        inject(last, &mut c);
        c.transfinite();
        levels.push(c);
    }
    levels
}

/// How one solve attempt ended.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Outcome {
    Converged,
    /// Iteration cap reached while still progressing.
    Capped,
    /// No fivefold progress over five cycles, or growth, or a non-finite value.
    Stalled,
}

/// Multigrid cycles over `levels` after the FMG start, recording `history`.
fn run_multigrid(
    levels: &mut [Level],
    mg: &MgParams,
    max_iterations: usize,
    tolerance: f64,
    detect_stall: bool,
    history: &mut Vec<IterationRecord>,
) -> Outcome {
    // Full multigrid start: coarsest solve, then each finer level = its own transfinite grid +
    // the interpolated correction of the coarser solution, one V-cycle each.
    let m = levels.len() - 1;
    solve_coarsest(&mut levels[m], mg);
    for l in (0..m).rev() {
        let (upper, lower) = levels.split_at_mut(l + 1);
        let (fine, coarse) = (&mut upper[l], &mut lower[0]);
        // Correction relative to the fine transfinite grid's coarse-node values.
        let pf = fine.p;
        let mut cx = vec![0.0; coarse.p * coarse.n];
        let mut cy = vec![0.0; coarse.p * coarse.n];
        for kc in 0..coarse.n {
            for ic in 0..coarse.p {
                let jc = kc * coarse.p + ic;
                let jf = 2 * kc * pf + 2 * ic;
                cx[jc] = coarse.x[jc] - fine.x[jf];
                cy[jc] = coarse.y[jc] - fine.y[jf];
            }
        }
        prolong_add(&cx, &cy, coarse.p, fine);
        if l > 0 {
            v_cycle(&mut levels[l..], mg);
        }
    }
    let mut prev_x = levels[0].x.clone();
    let mut prev_y = levels[0].y.clone();
    for _ in 0..max_iterations {
        let pre_residual = v_cycle(levels, mg);
        let f = &mut levels[0];
        let mut max2: f64 = 0.0;
        let mut bad = false;
        for j in 0..f.x.len() {
            let (dx, dy) = (f.x[j] - prev_x[j], f.y[j] - prev_y[j]);
            let d2 = dx * dx + dy * dy;
            bad |= !d2.is_finite();
            max2 = max2.max(d2);
        }
        let u = if bad { f64::NAN } else { max2.sqrt() };
        prev_x.copy_from_slice(&f.x);
        prev_y.copy_from_slice(&f.y);
        let r = match pre_residual {
            Some(r) => r,
            None => f.residual(),
        };
        history.push(IterationRecord {
            max_update_m: u,
            residual_m: r,
        });
        if !u.is_finite() || !r.is_finite() {
            return Outcome::Stalled;
        }
        if u <= tolerance {
            return Outcome::Converged;
        }
        let c = history.len();
        if detect_stall && c >= STALL_WINDOW * 2 {
            let before = history[c - 1 - STALL_WINDOW].max_update_m;
            if u > STALL_RATIO * before || u > 10.0 * history[0].max_update_m {
                return Outcome::Stalled;
            }
        }
    }
    Outcome::Capped
}

/// Cycles over which a multigrid solve must make progress.
const STALL_WINDOW: usize = 5;
/// Progress required over [`STALL_WINDOW`] cycles: the update must shrink below this fraction.
const STALL_RATIO: f64 = 0.2;
/// Rows and columns of coarse nodes, around a boundary step, where the fallback solve drops the
/// coarse-grid correction.
const FALLBACK_MASK: usize = 3;
/// The fallback solve's iteration cap, in multiples of [`MeshOptions::max_iterations`].
const FALLBACK_CAP: usize = 4;

/// Meshes one channel. `channel` only labels errors.
///
/// With multigrid, a solve that stalls (less than fivefold progress over five cycles, or
/// divergence) is restarted once from the transfinite grid in a safer mode: plain Gauss-Seidel
/// smoothing, and no coarse-grid correction within three coarse nodes of a boundary step (where
/// the coarse grids misrepresent the boundary), with four times the iteration cap. Deep steps
/// (a block filling more than about half a channel's height, rising over one node spacing) need
/// it; the paper's arena does not.
pub(crate) fn mesh_channel(
    channel: usize,
    bounds: &ChannelBounds,
    opts: &MeshOptions,
) -> Result<(Grid, MeshReport), SoleError> {
    let (p, n) = (opts.nodes_phi, opts.nodes_psi);
    let total0 = (p * n) as f64;
    let work = |levels: &[Level]| -> f64 {
        levels
            .iter()
            .map(|l| l.sweeps as f64 * (l.p * l.n) as f64 / total0)
            .sum()
    };
    let mut history = Vec::new();
    let mut attempts = 1;
    let mut spent = 0.0;
    let mut spent_fine = 0;
    let (mut levels, outcome) = match opts.solver {
        Solver::Sor { omega } => {
            let mut levels = build_levels(bounds, opts, false);
            let mut outcome = Outcome::Capped;
            for _ in 0..opts.max_iterations {
                let u = levels[0].sweep(omega);
                let r = levels[0].residual();
                history.push(IterationRecord {
                    max_update_m: u,
                    residual_m: r,
                });
                if !u.is_finite() || !r.is_finite() {
                    outcome = Outcome::Stalled;
                    break;
                }
                if u <= opts.tolerance_m {
                    outcome = Outcome::Converged;
                    break;
                }
            }
            (levels, outcome)
        }
        Solver::Multigrid {
            pre_sweeps,
            post_sweeps,
            coarsest_sweeps,
            smoother_omega,
        } => {
            let mut mg = MgParams {
                pre: pre_sweeps,
                post: post_sweeps,
                coarsest: coarsest_sweeps,
                coarsest_tol: 1e-3 * opts.tolerance_m,
                omega: smoother_omega,
                mask: 0,
            };
            let mut levels = build_levels(bounds, opts, true);
            let mut outcome = run_multigrid(
                &mut levels,
                &mg,
                opts.max_iterations,
                opts.tolerance_m,
                true,
                &mut history,
            );
            if outcome == Outcome::Stalled && levels.len() > 1 {
                spent = work(&levels);
                spent_fine = levels[0].sweeps;
                attempts = 2;
                history.clear();
                mg.omega = 1.0;
                mg.mask = FALLBACK_MASK;
                levels = build_levels(bounds, opts, true);
                outcome = run_multigrid(
                    &mut levels,
                    &mg,
                    opts.max_iterations.saturating_mul(FALLBACK_CAP),
                    opts.tolerance_m,
                    false,
                    &mut history,
                );
            }
            (levels, outcome)
        }
    };
    let last_update = history.last().map_or(f64::INFINITY, |h| h.max_update_m);
    if outcome != Outcome::Converged {
        return Err(SoleError::NotConverged {
            channel,
            iterations: history.len(),
            residual: last_update,
        });
    }
    let work_units = spent + work(&levels);
    let levels_used = levels.len();
    let fine_sweeps = spent_fine + levels[0].sweeps;
    let residual_m = levels[0].residual();
    let finest = levels.swap_remove(0);
    let grid = Grid {
        nodes_phi: p,
        nodes_psi: n,
        phi_min_m: bounds.x[0],
        dphi_m: finest.hphi,
        psi_min_m: bounds.psi_min,
        dpsi_m: finest.hpsi,
        x: finest.x,
        y: finest.y,
    };
    let min_jacobian = check_cells(channel, &grid)?;
    Ok((
        grid,
        MeshReport {
            iterations: history.len(),
            fine_sweeps,
            work_units,
            levels: levels_used,
            attempts,
            history,
            max_update_m: last_update,
            residual_m,
            min_jacobian,
        },
    ))
}

/// Checks every bilinear cell: its Jacobian `X_phi Y_psi - X_psi Y_phi` is affine in each local
/// coordinate, so positive at the four corners means positive on the whole cell (a convex,
/// counter-clockwise quadrilateral). Returns the smallest corner Jacobian.
pub(crate) fn check_cells(channel: usize, g: &Grid) -> Result<f64, SoleError> {
    let p = g.nodes_phi;
    let norm = 1.0 / (g.dphi_m * g.dpsi_m);
    let mut min_j = f64::INFINITY;
    for k in 0..g.nodes_psi - 1 {
        for i in 0..p - 1 {
            let at = |a: usize, b: usize| {
                let j = (k + b) * p + i + a;
                (g.x[j], g.y[j])
            };
            let (p00, p10, p01, p11) = (at(0, 0), at(1, 0), at(0, 1), at(1, 1));
            let e = |a: (f64, f64), b: (f64, f64)| (b.0 - a.0, b.1 - a.1);
            let cr = |u: (f64, f64), v: (f64, f64)| (u.0 * v.1 - u.1 * v.0) * norm;
            let bottom = e(p00, p10);
            let top = e(p01, p11);
            let left = e(p00, p01);
            let right = e(p10, p11);
            let jac = cr(bottom, left)
                .min(cr(bottom, right))
                .min(cr(top, left))
                .min(cr(top, right));
            if !(jac > 0.0) {
                return Err(SoleError::FoldedCell {
                    channel,
                    i,
                    k,
                    jacobian: jac,
                });
            }
            min_j = min_j.min(jac);
        }
    }
    Ok(min_j)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A channel over a bump: bottom `Y = 0` raised by a smooth hump, flat top at 1.
    fn bump(p: usize) -> ChannelBounds {
        let x: Vec<f64> = (0..p)
            .map(|i| -1.0 + 2.0 * i as f64 / (p - 1) as f64)
            .collect();
        let bottom = x
            .iter()
            .map(|&v: &f64| 0.4 * (-8.0 * v * v).exp())
            .collect();
        ChannelBounds {
            psi_min: 0.0,
            psi_max: 1.0,
            top: vec![1.0; p],
            bottom,
            x,
        }
    }

    #[test]
    fn rectangle_is_a_fixed_point() {
        // A straight channel: the uniform grid solves the equations exactly, in zero updates.
        let p = 17;
        let b = ChannelBounds {
            psi_min: 0.0,
            psi_max: 1.0,
            x: (0..p).map(|i| i as f64 / 16.0).collect(),
            bottom: vec![0.0; p],
            top: vec![1.0; p],
        };
        let opts = MeshOptions {
            nodes_phi: p,
            nodes_psi: 9,
            ..MeshOptions::default()
        };
        let (g, r) = mesh_channel(0, &b, &opts).expect("meshes");
        assert!(r.residual_m < 1e-12);
        assert!((g.x[17 * 4 + 3] - 3.0 / 16.0).abs() < 1e-12);
        assert!((g.y[17 * 4 + 3] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn multigrid_and_sor_agree() {
        let b = bump(33);
        let mg = MeshOptions {
            nodes_phi: 33,
            nodes_psi: 17,
            ..MeshOptions::default()
        };
        let sor = MeshOptions {
            solver: Solver::Sor { omega: 1.7 },
            max_iterations: 5000,
            ..mg
        };
        let (g1, r1) = mesh_channel(0, &b, &mg).expect("mg");
        let (g2, r2) = mesh_channel(0, &b, &sor).expect("sor");
        assert!(r1.levels >= 3, "{}", r1.levels);
        assert!(r1.residual_m < 1e-9 && r2.residual_m < 1e-9);
        let diff =
            g1.x.iter()
                .zip(&g2.x)
                .chain(g1.y.iter().zip(&g2.y))
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
        assert!(diff < 1e-7, "{diff}");
        // The solution moved away from the transfinite start (the test would pass trivially
        // otherwise) and multigrid did it in fewer iterations.
        assert!(
            r1.iterations < r2.iterations / 5,
            "{} {}",
            r1.iterations,
            r2.iterations
        );
        assert!(r1.history.iter().any(|h| h.max_update_m > 1e-6) || r1.fine_sweeps > 2);
    }

    #[test]
    fn iteration_cap_gives_not_converged() {
        let b = bump(33);
        let opts = MeshOptions {
            nodes_phi: 33,
            nodes_psi: 17,
            max_iterations: 3,
            solver: Solver::Sor { omega: 1.0 },
            ..MeshOptions::default()
        };
        match mesh_channel(2, &b, &opts) {
            Err(SoleError::NotConverged {
                channel,
                iterations,
                residual,
            }) => {
                assert_eq!((channel, iterations), (2, 3));
                assert!(residual > 1e-9);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn folded_cell_is_named() {
        let mut g = Grid {
            nodes_phi: 3,
            nodes_psi: 3,
            phi_min_m: 0.0,
            dphi_m: 1.0,
            psi_min_m: 0.0,
            dpsi_m: 1.0,
            x: vec![0.0, 1.0, 2.0, 0.0, 1.0, 2.0, 0.0, 1.0, 2.0],
            y: vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0],
        };
        assert_eq!(check_cells(0, &g), Ok(1.0));
        // Push the centre node past its right neighbour: cells (0, *) and (1, *) fold.
        g.x[4] = 2.5;
        assert!(matches!(
            check_cells(1, &g),
            Err(SoleError::FoldedCell {
                channel: 1,
                i: 1,
                k: 0,
                ..
            })
        ));
    }
}
