//! The SOLE map: channels meshed once, then agents mapped between the arena and the planning
//! plane (Algorithm 5).
//!
//! Forward map `(phi, psi) -> (X, Y)`: bicubic Hermite interpolation of each channel's grid, with
//! nodal derivatives `X_phi`, `X_psi`, `X_phipsi` (and the same for `Y`) by second-order finite
//! differences (one-sided at the grid's edges). Neighbouring cells share the nodal data of their
//! common edge, so the map is C1 across cells and `d(x, y)/dt = J dphi/dt` is continuous. (Each
//! channel has its own grid; agents never change channel, since `psi` stays fixed.)
//!
//! Inverse map `(X, Y) -> (phi, psi)`: candidate cells from a uniform bucket grid over
//! conservative cell bounding boxes (the bounding box of the cell's Bezier control net), a
//! bilinear inversion of the cell's corners as the first guess, then Newton on the bicubic cell
//! map, so the inverse inverts exactly the map agents fly. A point on the line shared by two
//! channels belongs to the upper one (Eq. `nj`'s half-open intervals).
//!
//! Clearance of a grid line `psi = const` is sampled at `clearance_samples_per_cell` points per
//! cell along `phi` (8 by default: every 3 mm of `phi` at 201 nodes over 5 m). Between two
//! samples at distances `d0`, `d1` from an obstacle, with `l` a bound on the arc length between
//! them, the distance is at least `(d0 + d1 - l) / 2` (distance is 1-Lipschitz). `l` is rigorous:
//! along `phi` each cell's curve is a cubic, and its speed is bounded by its Bezier hodograph's
//! control points. Where that bound does not certify `mu + eta` but both samples do, the piece is
//! bisected, up to ten times. The result is the *guaranteed* clearance checked against
//! `mu + eta`.

use super::channels::{self, Arena};
use super::mesh::{self, Grid, MeshReport};
use super::obstacles::{Body, Obstacle};
use super::{Frame, Point, SoleError, SoleOptions};

/// A position in the planning plane: channel `j` and `(phi, psi)` in its rectangle `S_j`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanningPoint {
    /// Channel index (0 = bottom channel).
    pub channel: usize,
    /// Potential `phi`, metres (equals X on the channel's bottom and top boundaries).
    pub phi_m: f64,
    /// Stream value `psi`, metres, in `[Ybar_j, Ybar_{j+1}]`; grid lines `psi = const` are the
    /// agents' paths (on the arena's left and right edges, Y is linear in `psi`).
    pub psi_m: f64,
}

/// The forward map at a planning point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Forward {
    /// Position, metres, world frame.
    pub position: Point,
    /// `d(x, y)/dphi`, world frame, dimensionless (metres per metre of `phi`).
    pub d_dphi: Point,
    /// `d(x, y)/dpsi`, world frame, dimensionless.
    pub d_dpsi: Point,
}

/// The verified clearance of one grid line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Clearance {
    /// Smallest sampled distance to any uninflated obstacle, metres (infinite without obstacles).
    pub sampled_m: f64,
    /// Lower bound between samples (see the module docs), metres.
    pub guaranteed_m: f64,
    /// The obstacle attaining `guaranteed_m`, if any.
    pub obstacle: Option<usize>,
    /// Where along the line, `phi`, metres.
    pub phi_m: f64,
    /// Number of samples taken (bisections included).
    pub samples: usize,
}

/// One agent's planned motion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgentMotion {
    /// The new planning point (`psi` unchanged).
    pub planning: PlanningPoint,
    /// Desired position, metres, world frame.
    pub position: Point,
    /// Velocity feed-forward `d(x, y)/dphi * dphi/dt`, metres per second, world frame (zero once
    /// the agent has reached the end of its channel). `|d(x, y)/dphi|` is about 1 mid-channel
    /// but grows on lines that hug a boundary step (up to about 8 on the paper's arena, 2 % of
    /// the channel height from a rectangle's face): a speed limit must scale the `phi` rate.
    pub velocity_mps: Point,
    /// True when `phi` was clamped to the channel's end.
    pub arrived: bool,
}

/// One meshed channel with its Hermite data.
#[derive(Clone, Debug, PartialEq)]
struct ChannelMesh {
    grid: Grid,
    report: MeshReport,
    psi_max: f64,
    /// Nodal derivatives in cell units (`dP/du = dP/dphi * dphi` etc.), channel frame.
    xu: Vec<f64>,
    xv: Vec<f64>,
    xuv: Vec<f64>,
    yu: Vec<f64>,
    yv: Vec<f64>,
    yuv: Vec<f64>,
}

/// Second-order first differences along one grid direction, in index units.
fn differentiate(f: &[f64], p: usize, n: usize, along_phi: bool) -> Vec<f64> {
    let (len, stride) = if along_phi { (p, 1) } else { (n, p) };
    let mut out = vec![0.0; f.len()];
    for line in 0..(if along_phi { n } else { p }) {
        let base = if along_phi { line * p } else { line };
        let at = |t: usize| f[base + t * stride];
        for t in 0..len {
            let d = if t == 0 {
                0.5 * (-3.0 * at(0) + 4.0 * at(1) - at(2))
            } else if t == len - 1 {
                0.5 * (3.0 * at(t) - 4.0 * at(t - 1) + at(t - 2))
            } else {
                0.5 * (at(t + 1) - at(t - 1))
            };
            out[base + t * stride] = d;
        }
    }
    out
}

/// Cubic Hermite basis: values `[h0, h1, g0, g1]` and their derivatives at `t`.
#[inline]
fn basis(t: f64) -> ([f64; 4], [f64; 4]) {
    let t2 = t * t;
    let t3 = t2 * t;
    (
        [
            2.0 * t3 - 3.0 * t2 + 1.0,
            -2.0 * t3 + 3.0 * t2,
            t3 - 2.0 * t2 + t,
            t3 - t2,
        ],
        [
            6.0 * t2 - 6.0 * t,
            -6.0 * t2 + 6.0 * t,
            3.0 * t2 - 4.0 * t + 1.0,
            3.0 * t2 - 2.0 * t,
        ],
    )
}

impl ChannelMesh {
    fn new(grid: Grid, report: MeshReport, psi_max: f64) -> Self {
        let (p, n) = (grid.nodes_phi, grid.nodes_psi);
        let xu = differentiate(&grid.x, p, n, true);
        let yu = differentiate(&grid.y, p, n, true);
        let xv = differentiate(&grid.x, p, n, false);
        let yv = differentiate(&grid.y, p, n, false);
        let xuv = differentiate(&xu, p, n, false);
        let yuv = differentiate(&yu, p, n, false);
        ChannelMesh {
            grid,
            report,
            psi_max,
            xu,
            xv,
            xuv,
            yu,
            yv,
            yuv,
        }
    }

    fn cells_phi(&self) -> usize {
        self.grid.nodes_phi - 1
    }

    fn cells_psi(&self) -> usize {
        self.grid.nodes_psi - 1
    }

    /// Bicubic patch of cell `(i, k)` at local `(u, v)` (channel frame): position, `dP/du`,
    /// `dP/dv` (cell units).
    fn eval(&self, i: usize, k: usize, u: f64, v: f64) -> (Point, Point, Point) {
        let p = self.grid.nodes_phi;
        let (bu, du) = basis(u);
        let (bv, dv) = basis(v);
        let mut out = [0.0; 6];
        for b in 0..2 {
            for a in 0..2 {
                let j = (k + b) * p + i + a;
                // Weights of value, u-slope, v-slope, twist for position, d/du, d/dv.
                let w = [
                    (
                        bu[a] * bv[b],
                        bu[2 + a] * bv[b],
                        bu[a] * bv[2 + b],
                        bu[2 + a] * bv[2 + b],
                    ),
                    (
                        du[a] * bv[b],
                        du[2 + a] * bv[b],
                        du[a] * bv[2 + b],
                        du[2 + a] * bv[2 + b],
                    ),
                    (
                        bu[a] * dv[b],
                        bu[2 + a] * dv[b],
                        bu[a] * dv[2 + b],
                        bu[2 + a] * dv[2 + b],
                    ),
                ];
                for (slot, (w0, w1, w2, w3)) in w.iter().enumerate() {
                    out[2 * slot] +=
                        w0 * self.grid.x[j] + w1 * self.xu[j] + w2 * self.xv[j] + w3 * self.xuv[j];
                    out[2 * slot + 1] +=
                        w0 * self.grid.y[j] + w1 * self.yu[j] + w2 * self.yv[j] + w3 * self.yuv[j];
                }
            }
        }
        (
            Point::new(out[0], out[1]),
            Point::new(out[2], out[3]),
            Point::new(out[4], out[5]),
        )
    }

    /// Cell and local coordinates of `(phi, psi)`, or `None` outside `S_j` (beyond a rounding
    /// tolerance).
    fn locate(&self, phi: f64, psi: f64) -> Option<(usize, usize, f64, f64)> {
        let g = &self.grid;
        let s = (phi - g.phi_min_m) / g.dphi_m;
        let t = (psi - g.psi_min_m) / g.dpsi_m;
        let (ni, nk) = (self.cells_phi() as f64, self.cells_psi() as f64);
        const SLACK: f64 = 1e-9;
        if !(s >= -SLACK && s <= ni + SLACK && t >= -SLACK && t <= nk + SLACK) {
            return None;
        }
        let s = s.clamp(0.0, ni);
        let t = t.clamp(0.0, nk);
        let i = (s.floor() as usize).min(self.cells_phi() - 1);
        let k = (t.floor() as usize).min(self.cells_psi() - 1);
        Some((i, k, s - i as f64, t - k as f64))
    }

    /// Bounding box `[x_lo, x_hi, y_lo, y_hi]` of cell `(i, k)`'s Bezier control net, which
    /// contains the whole bicubic patch.
    fn cell_box(&self, i: usize, k: usize) -> [f64; 4] {
        let p = self.grid.nodes_phi;
        let mut bx = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for b in 0..2 {
            for a in 0..2 {
                let j = (k + b) * p + i + a;
                let ex = (self.xu[j].abs() + self.xv[j].abs()) / 3.0 + self.xuv[j].abs() / 9.0;
                let ey = (self.yu[j].abs() + self.yv[j].abs()) / 3.0 + self.yuv[j].abs() / 9.0;
                bx[0] = bx[0].min(self.grid.x[j] - ex);
                bx[1] = bx[1].max(self.grid.x[j] + ex);
                bx[2] = bx[2].min(self.grid.y[j] - ey);
                bx[3] = bx[3].max(self.grid.y[j] + ey);
            }
        }
        bx
    }

    /// Inverts the bicubic map of cell `(i, k)` at `q` (channel frame): local `(u, v)` if `q` is
    /// in the cell.
    fn invert_cell(&self, i: usize, k: usize, q: Point) -> Option<(f64, f64)> {
        let p = self.grid.nodes_phi;
        let node = |a: usize, b: usize| {
            let j = (k + b) * p + i + a;
            Point::new(self.grid.x[j], self.grid.y[j])
        };
        let (p00, p10, p01, p11) = (node(0, 0), node(1, 0), node(0, 1), node(1, 1));
        // First guess: Newton on the bilinear quad.
        let (mut u, mut v) = (0.5, 0.5);
        for _ in 0..8 {
            let f = Point::new(
                (1.0 - u) * (1.0 - v) * p00.x
                    + u * (1.0 - v) * p10.x
                    + (1.0 - u) * v * p01.x
                    + u * v * p11.x
                    - q.x,
                (1.0 - u) * (1.0 - v) * p00.y
                    + u * (1.0 - v) * p10.y
                    + (1.0 - u) * v * p01.y
                    + u * v * p11.y
                    - q.y,
            );
            let fu = Point::new(
                (1.0 - v) * (p10.x - p00.x) + v * (p11.x - p01.x),
                (1.0 - v) * (p10.y - p00.y) + v * (p11.y - p01.y),
            );
            let fv = Point::new(
                (1.0 - u) * (p01.x - p00.x) + u * (p11.x - p10.x),
                (1.0 - u) * (p01.y - p00.y) + u * (p11.y - p10.y),
            );
            let det = fu.cross(fv);
            if !(det.abs() > 0.0) {
                break;
            }
            u -= (f.x * fv.y - f.y * fv.x) / det;
            v -= (fu.x * f.y - fu.y * f.x) / det;
            if !(u.is_finite() && v.is_finite()) {
                u = 0.5;
                v = 0.5;
                break;
            }
        }
        u = u.clamp(0.0, 1.0);
        v = v.clamp(0.0, 1.0);
        // Newton on the bicubic patch, steps capped at half a cell.
        let mut converged = false;
        for _ in 0..40 {
            let (pt, pu, pv) = self.eval(i, k, u, v);
            let f = pt.sub(q);
            let det = pu.cross(pv);
            if !(det.abs() > 0.0) {
                return None;
            }
            let mut du = (f.x * pv.y - f.y * pv.x) / det;
            let mut dv = (pu.x * f.y - pu.y * f.x) / det;
            let big = du.abs().max(dv.abs());
            if big > 0.5 {
                du *= 0.5 / big;
                dv *= 0.5 / big;
            }
            u -= du;
            v -= dv;
            if !(u > -0.5 && u < 1.5 && v > -0.5 && v < 1.5) {
                return None;
            }
            if big < 1e-14 {
                converged = true;
                break;
            }
        }
        let (pt, _, _) = self.eval(i, k, u, v);
        let err = pt.sub(q).norm();
        const INSIDE: f64 = 1e-10;
        let range = -INSIDE..=1.0 + INSIDE;
        let inside = range.contains(&u) && range.contains(&v);
        (inside && (converged || err < 1e-11)).then(|| (u.clamp(0.0, 1.0), v.clamp(0.0, 1.0)))
    }

    /// Upper bound of `|dP/dphi|` along the line of local ordinate `v` through cell `(i, k)`
    /// (dimensionless): `u -> P(u, v)` is a cubic whose derivative is a quadratic Bezier curve
    /// with control points `T0`, `3 (P1 - P0) - T0 - T1`, `T1` (`T` the end slopes), so it lies in
    /// their convex hull.
    fn speed_bound(&self, i: usize, k: usize, v: f64) -> f64 {
        let (p0, t0, _) = self.eval(i, k, 0.0, v);
        let (p1, t1, _) = self.eval(i, k, 1.0, v);
        let mid = p1.sub(p0).scale(3.0).sub(t0).sub(t1);
        t0.norm().max(t1.norm()).max(mid.norm()) / self.grid.dphi_m
    }

    /// Checks the bicubic Jacobian at every node and cell centre.
    fn check_bicubic(&self, channel: usize) -> Result<(), SoleError> {
        let p = self.grid.nodes_phi;
        for k in 0..self.grid.nodes_psi {
            for i in 0..p {
                let j = k * p + i;
                let jac = self.xu[j] * self.yv[j] - self.xv[j] * self.yu[j];
                if !(jac > 0.0) {
                    return Err(SoleError::FoldedCell {
                        channel,
                        i: i.min(p - 2),
                        k: k.min(self.grid.nodes_psi - 2),
                        jacobian: jac,
                    });
                }
            }
        }
        for k in 0..self.cells_psi() {
            for i in 0..self.cells_phi() {
                let (_, pu, pv) = self.eval(i, k, 0.5, 0.5);
                let jac = pu.cross(pv);
                if !(jac > 0.0) {
                    return Err(SoleError::FoldedCell {
                        channel,
                        i,
                        k,
                        jacobian: jac,
                    });
                }
            }
        }
        Ok(())
    }
}

/// A uniform bucket grid over the cells' bounding boxes, compressed rows of global cell ids.
#[derive(Clone, Debug, PartialEq)]
struct Buckets {
    x0: f64,
    y0: f64,
    inv_w: f64,
    inv_h: f64,
    nx: usize,
    ny: usize,
    starts: Vec<usize>,
    items: Vec<usize>,
    boxes: Vec<[f64; 4]>,
}

/// Largest bucket count per axis.
const MAX_BUCKETS_PER_AXIS: usize = 1024;

impl Buckets {
    fn new(boxes: Vec<[f64; 4]>, cell_w: f64, cell_h: f64) -> Self {
        let x0 = boxes.iter().map(|b| b[0]).fold(f64::INFINITY, f64::min);
        let x1 = boxes.iter().map(|b| b[1]).fold(f64::NEG_INFINITY, f64::max);
        let y0 = boxes.iter().map(|b| b[2]).fold(f64::INFINITY, f64::min);
        let y1 = boxes.iter().map(|b| b[3]).fold(f64::NEG_INFINITY, f64::max);
        // Buckets about two cells across.
        let count = |extent: f64, cell: f64| {
            let c = (extent / (2.0 * cell)).ceil();
            if c.is_finite() && c >= 1.0 {
                (c as usize).min(MAX_BUCKETS_PER_AXIS)
            } else {
                1
            }
        };
        let nx = count(x1 - x0, cell_w);
        let ny = count(y1 - y0, cell_h);
        let inv_w = nx as f64 / (x1 - x0).max(f64::MIN_POSITIVE);
        let inv_h = ny as f64 / (y1 - y0).max(f64::MIN_POSITIVE);
        let mut b = Buckets {
            x0,
            y0,
            inv_w,
            inv_h,
            nx,
            ny,
            starts: vec![0; nx * ny + 1],
            items: Vec::new(),
            boxes,
        };
        let ranges: Vec<(usize, usize, usize, usize)> = b
            .boxes
            .iter()
            .map(|bx| {
                let (i0, j0) = b.bucket_of(bx[0], bx[2]);
                let (i1, j1) = b.bucket_of(bx[1], bx[3]);
                (i0, i1, j0, j1)
            })
            .collect();
        for &(i0, i1, j0, j1) in &ranges {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    b.starts[j * nx + i + 1] += 1;
                }
            }
        }
        for s in 1..b.starts.len() {
            b.starts[s] += b.starts[s - 1];
        }
        let mut fill = b.starts.clone();
        b.items = vec![0; b.starts[nx * ny]];
        for (cell, &(i0, i1, j0, j1)) in ranges.iter().enumerate() {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let slot = &mut fill[j * nx + i];
                    b.items[*slot] = cell;
                    *slot += 1;
                }
            }
        }
        b
    }

    fn bucket_of(&self, x: f64, y: f64) -> (usize, usize) {
        let clampi = |v: f64, n: usize| {
            if v.is_nan() || v < 0.0 {
                0
            } else {
                (v as usize).min(n - 1)
            }
        };
        (
            clampi((x - self.x0) * self.inv_w, self.nx),
            clampi((y - self.y0) * self.inv_h, self.ny),
        )
    }

    /// Cells whose box holds `q`, in increasing id order.
    fn candidates(&self, q: Point) -> impl DoubleEndedIterator<Item = usize> + '_ {
        let (i, j) = self.bucket_of(q.x, q.y);
        let b = j * self.nx + i;
        self.items[self.starts[b]..self.starts[b + 1]]
            .iter()
            .copied()
            .filter(move |&c| {
                let bx = self.boxes[c];
                q.x >= bx[0] && q.x <= bx[1] && q.y >= bx[2] && q.y <= bx[3]
            })
    }
}

/// Bisections allowed per sample piece when certifying clearance (pieces down to 1/1024 of the
/// sampling step).
const MAX_BISECTIONS: u32 = 10;

/// A piece of grid line between two samples, with the distances of its ends to one obstacle.
#[derive(Clone, Copy)]
struct Piece {
    phi0: f64,
    p0: Point,
    d0: f64,
    phi1: f64,
    p1: Point,
    d1: f64,
    /// Bound on `|d(X, Y)/dphi|` over the piece (dimensionless).
    speed: f64,
}

/// A meshed obstacle-laden arena: build once, then map agents.
#[derive(Clone, Debug, PartialEq)]
pub struct SoleMap {
    frame: Frame,
    arena: Arena,
    bodies: Vec<Body>,
    row_of: Vec<usize>,
    rows: Vec<f64>,
    channels: Vec<ChannelMesh>,
    /// First global cell id of each channel.
    cell_offset: Vec<usize>,
    buckets: Buckets,
    required_m: f64,
    samples_per_cell: usize,
}

impl SoleMap {
    /// Builds the map: validates the inputs, rotates the obstacles into the channel frame, groups
    /// them into rows, builds and meshes every channel, and indexes the cells for the inverse map.
    ///
    /// Every cell is checked twice: the bilinear quadrilateral of its four nodes must have a
    /// positive Jacobian at its corners (so on the whole quad), and the bicubic map agents fly
    /// must have a positive Jacobian at every node and cell centre. A failure is
    /// [`SoleError::FoldedCell`] naming the channel and cell.
    pub fn build(
        arena: &Arena,
        obstacles: &[Obstacle],
        options: &SoleOptions,
    ) -> Result<Self, SoleError> {
        arena.validate()?;
        options.mesh.validate()?;
        let margins_ok = [options.agent_radius_m, options.tracking_error_m]
            .iter()
            .all(|m| m.is_finite() && *m >= 0.0);
        if !margins_ok {
            return Err(SoleError::InvalidOptions(
                "mu and eta must be finite and >= 0",
            ));
        }
        if !options.theta_rad.is_finite() {
            return Err(SoleError::InvalidOptions("theta must be finite"));
        }
        if !(options.min_channel_height_m.is_finite() && options.min_channel_height_m > 0.0) {
            return Err(SoleError::InvalidOptions(
                "min channel height must be positive",
            ));
        }
        if options.clearance_samples_per_cell == 0 || options.clearance_samples_per_cell > 1024 {
            return Err(SoleError::InvalidOptions(
                "clearance samples per cell must be 1..=1024",
            ));
        }
        let frame = Frame::new(options.theta_rad);
        let bodies = obstacles
            .iter()
            .enumerate()
            .map(|(k, o)| o.to_body(k, &frame))
            .collect::<Result<Vec<_>, _>>()?;
        let inflation = options.agent_radius_m + options.tracking_error_m;
        let rows = channels::assign_rows(&options.rows, &bodies, arena)?;
        let bounds = channels::channel_bounds(
            arena,
            &rows,
            &bodies,
            inflation,
            options.mesh.nodes_phi,
            options.min_channel_height_m,
        )?;
        let mut meshes = Vec::with_capacity(bounds.len());
        for (j, b) in bounds.iter().enumerate() {
            let (grid, report) = mesh::mesh_channel(j, b, &options.mesh)?;
            let cm = ChannelMesh::new(grid, report, b.psi_max);
            cm.check_bicubic(j)?;
            meshes.push(cm);
        }
        let mut boxes = Vec::new();
        let mut cell_offset = Vec::with_capacity(meshes.len());
        for cm in &meshes {
            cell_offset.push(boxes.len());
            for k in 0..cm.cells_psi() {
                for i in 0..cm.cells_phi() {
                    boxes.push(cm.cell_box(i, k));
                }
            }
        }
        let dphi = meshes.first().map_or(1.0, |c| c.grid.dphi_m);
        let dpsi = meshes
            .iter()
            .map(|c| c.grid.dpsi_m)
            .fold(f64::INFINITY, f64::min);
        let buckets = Buckets::new(boxes, dphi, dpsi);
        Ok(SoleMap {
            frame,
            arena: *arena,
            bodies,
            row_of: rows.row_of,
            rows: rows.ordinates,
            channels: meshes,
            cell_offset,
            buckets,
            required_m: inflation,
            samples_per_cell: options.clearance_samples_per_cell,
        })
    }

    /// Row ordinates `Ybar_1..Ybar_no`, metres, channel frame.
    pub fn rows(&self) -> &[f64] {
        &self.rows
    }

    /// The row (0-based: row `O_{r+1}`) of obstacle `k`.
    pub fn obstacle_row(&self, k: usize) -> Option<usize> {
        self.row_of.get(k).copied()
    }

    /// Number of channels (`no + 1`).
    pub fn channel_count(&self) -> usize {
        self.channels.len()
    }

    /// The arena, channel frame.
    pub fn arena(&self) -> &Arena {
        &self.arena
    }

    /// Channel `j`'s grid (channel frame).
    pub fn grid(&self, j: usize) -> Option<&Grid> {
        self.channels.get(j).map(|c| &c.grid)
    }

    /// How channel `j`'s grid was solved.
    pub fn report(&self, j: usize) -> Option<&MeshReport> {
        self.channels.get(j).map(|c| &c.report)
    }

    /// Channel `j`'s `psi` range `[Ybar_j, Ybar_{j+1}]`, metres.
    pub fn psi_range(&self, j: usize) -> Option<(f64, f64)> {
        self.channels.get(j).map(|c| (c.grid.psi_min_m, c.psi_max))
    }

    /// The `phi` range `[Xmin, Xmax]` shared by all channels, metres.
    pub fn phi_range(&self) -> (f64, f64) {
        (self.arena.x_min_m, self.arena.x_max_m)
    }

    /// Required clearance `mu + eta`, metres.
    pub fn required_clearance_m(&self) -> f64 {
        self.required_m
    }

    /// Forward map: position and derivatives at a planning point.
    pub fn forward(&self, q: &PlanningPoint) -> Result<Forward, SoleError> {
        let cm = self
            .channels
            .get(q.channel)
            .ok_or(SoleError::OutsidePlanningSpace)?;
        let (i, k, u, v) = cm
            .locate(q.phi_m, q.psi_m)
            .ok_or(SoleError::OutsidePlanningSpace)?;
        let (pt, pu, pv) = cm.eval(i, k, u, v);
        Ok(Forward {
            position: self.frame.to_world(pt),
            d_dphi: self.frame.to_world(pu.scale(1.0 / cm.grid.dphi_m)),
            d_dpsi: self.frame.to_world(pv.scale(1.0 / cm.grid.dpsi_m)),
        })
    }

    /// Inverse map: the planning point of a world position, or `None` outside every channel.
    pub fn inverse(&self, position: Point) -> Option<PlanningPoint> {
        if !position.is_finite() {
            return None;
        }
        let q = self.frame.to_channel(position);
        // Highest id first: the upper channel wins on a shared boundary.
        for cell in self.buckets.candidates(q).rev() {
            let ch = self.cell_offset.partition_point(|&o| o <= cell) - 1;
            let cm = &self.channels[ch];
            let local = cell - self.cell_offset[ch];
            let (i, k) = (local % cm.cells_phi(), local / cm.cells_phi());
            if let Some((u, v)) = cm.invert_cell(i, k, q) {
                return Some(PlanningPoint {
                    channel: ch,
                    phi_m: cm.grid.phi_min_m + (i as f64 + u) * cm.grid.dphi_m,
                    psi_m: cm.grid.psi_min_m + (k as f64 + v) * cm.grid.dpsi_m,
                });
            }
        }
        None
    }

    /// Smallest signed distance from a channel-frame point to the uninflated obstacles.
    fn nearest_obstacle(&self, q: Point) -> (f64, Option<usize>) {
        let mut best = (f64::INFINITY, None);
        for (k, b) in self.bodies.iter().enumerate() {
            let d = b.signed_distance(q);
            if d < best.0 {
                best = (d, Some(k));
            }
        }
        best
    }

    /// Verified clearance of the line `psi = q.psi_m` of channel `q.channel` over
    /// `phi in [phi_a, phi_b]`.
    fn clearance_between(
        &self,
        q: &PlanningPoint,
        phi_a: f64,
        phi_b: f64,
    ) -> Result<Clearance, SoleError> {
        let cm = self
            .channels
            .get(q.channel)
            .ok_or(SoleError::OutsidePlanningSpace)?;
        let (lo, hi) = if phi_a <= phi_b {
            (phi_a, phi_b)
        } else {
            (phi_b, phi_a)
        };
        let cells = ((hi - lo) / cm.grid.dphi_m).ceil().max(1.0);
        let steps = (cells as usize)
            .saturating_mul(self.samples_per_cell)
            .max(1);
        let mut out = Clearance {
            sampled_m: f64::INFINITY,
            guaranteed_m: f64::INFINITY,
            obstacle: None,
            phi_m: lo,
            samples: steps + 1,
        };
        let nb = self.bodies.len();
        let mut prev_d = vec![0.0; nb];
        let mut cur_d = vec![0.0; nb];
        let mut prev: Option<(f64, Point, usize)> = None;
        let at = |phi: f64| -> Result<Point, SoleError> {
            let (i, k, u, v) = cm
                .locate(phi, q.psi_m)
                .ok_or(SoleError::OutsidePlanningSpace)?;
            Ok(cm.eval(i, k, u, v).0)
        };
        // Speed bounds of the cells the line crosses, computed once each.
        let mut speeds = vec![f64::NAN; cm.cells_phi()];
        for s in 0..=steps {
            let phi = if s == steps {
                hi
            } else {
                lo + (hi - lo) * s as f64 / steps as f64
            };
            let (i, k, u, v) = cm
                .locate(phi, q.psi_m)
                .ok_or(SoleError::OutsidePlanningSpace)?;
            let pt = cm.eval(i, k, u, v).0;
            let speed = match prev {
                None => 0.0,
                Some((_, _, pi)) => {
                    let mut m: f64 = 0.0;
                    let first = pi.min(i);
                    for (c, slot) in speeds
                        .iter_mut()
                        .enumerate()
                        .skip(first)
                        .take(pi.max(i) - first + 1)
                    {
                        if slot.is_nan() {
                            *slot = cm.speed_bound(c, k, v);
                        }
                        m = m.max(*slot);
                    }
                    m
                }
            };
            for (ob, b) in self.bodies.iter().enumerate() {
                let d = b.signed_distance(pt);
                cur_d[ob] = d;
                out.sampled_m = out.sampled_m.min(d);
                let bound = match prev {
                    None => d,
                    Some((pphi, ppt, _)) => {
                        let piece = Piece {
                            phi0: pphi,
                            p0: ppt,
                            d0: prev_d[ob],
                            phi1: phi,
                            p1: pt,
                            d1: d,
                            speed,
                        };
                        self.piece_bound(b, &piece, &at, MAX_BISECTIONS, &mut out.samples)?
                    }
                };
                if bound < out.guaranteed_m {
                    out.guaranteed_m = bound;
                    out.obstacle = Some(ob);
                    out.phi_m = phi;
                }
            }
            std::mem::swap(&mut prev_d, &mut cur_d);
            prev = Some((phi, pt, i));
        }
        Ok(out)
    }

    /// Lower bound of the distance to `b` along a piece of grid line between two samples:
    /// `(d0 + d1 - l) / 2` with `l` a bound on the piece's arc length (the distance is
    /// 1-Lipschitz); while that does not certify the required clearance, but both ends do, the
    /// piece is bisected (at most `depth` times).
    fn piece_bound(
        &self,
        b: &Body,
        piece: &Piece,
        at: &dyn Fn(f64) -> Result<Point, SoleError>,
        depth: u32,
        samples: &mut usize,
    ) -> Result<f64, SoleError> {
        let l = (piece.speed * (piece.phi1 - piece.phi0).abs()).max(piece.p1.sub(piece.p0).norm());
        let bound = 0.5 * (piece.d0 + piece.d1 - l);
        let ends_ok = piece.d0.min(piece.d1) >= self.required_m;
        if bound >= self.required_m || !ends_ok || depth == 0 {
            return Ok(bound);
        }
        let phi = 0.5 * (piece.phi0 + piece.phi1);
        let pm = at(phi)?;
        let dm = b.signed_distance(pm);
        *samples += 1;
        let left = Piece {
            phi1: phi,
            p1: pm,
            d1: dm,
            ..*piece
        };
        let right = Piece {
            phi0: phi,
            p0: pm,
            d0: dm,
            ..*piece
        };
        let a = self.piece_bound(b, &left, at, depth - 1, samples)?;
        let c = self.piece_bound(b, &right, at, depth - 1, samples)?;
        Ok(a.min(c))
    }

    /// Verified clearance of the whole grid line through `q` (`phi` over `[Xmin, Xmax]`).
    pub fn line_clearance(&self, q: &PlanningPoint) -> Result<Clearance, SoleError> {
        let (a, b) = self.phi_range();
        self.clearance_between(q, a, b)
    }

    /// Places agents (Algorithm 5 lines 7-9): each start must be outside every obstacle and in a
    /// channel, and its whole grid line must clear every obstacle by `mu + eta`. Errors name the
    /// agent (its index in `starts`).
    ///
    /// A start exactly on a row's ordinate lies on a channel boundary, which touches the inflated
    /// obstacles: its line is exactly `mu + eta` away in places and cannot be certified (expect
    /// [`SoleError::InsufficientClearance`]). Start agents strictly inside a channel; a tenth of
    /// a millimetre suffices on the paper's arena.
    pub fn place_agents(&self, starts: &[Point]) -> Result<Vec<PlanningPoint>, SoleError> {
        let mut out = Vec::with_capacity(starts.len());
        for (agent, &s) in starts.iter().enumerate() {
            let q = self.locate_agent(agent, s)?;
            let c = self.line_clearance(&q)?;
            self.check_clearance(agent, &c)?;
            out.push(q);
        }
        Ok(out)
    }

    fn locate_agent(&self, agent: usize, s: Point) -> Result<PlanningPoint, SoleError> {
        let outside = SoleError::AgentOutsideChannels {
            agent,
            x_m: s.x,
            y_m: s.y,
        };
        if !s.is_finite() {
            return Err(outside);
        }
        let (d, ob) = self.nearest_obstacle(self.frame.to_channel(s));
        if let (true, Some(obstacle)) = (d < 0.0, ob) {
            return Err(SoleError::AgentInObstacle { agent, obstacle });
        }
        self.inverse(s).ok_or(outside)
    }

    fn check_clearance(&self, agent: usize, c: &Clearance) -> Result<(), SoleError> {
        match c.obstacle {
            Some(obstacle) if !(c.guaranteed_m >= self.required_m) => {
                Err(SoleError::InsufficientClearance {
                    agent,
                    obstacle,
                    clearance_m: c.guaranteed_m,
                    required_m: self.required_m,
                    phi_m: c.phi_m,
                })
            }
            _ => Ok(()),
        }
    }

    /// Advances every agent by `dphi_m` along its grid line (Algorithm 5 lines 12-15) and returns
    /// its new position and velocity feed-forward for a step of `dt_s` seconds. `phi` is clamped
    /// to the channel's ends. The swept part of each line is re-verified against `mu + eta`.
    pub fn advance(
        &self,
        agents: &[PlanningPoint],
        dphi_m: f64,
        dt_s: f64,
    ) -> Result<Vec<AgentMotion>, SoleError> {
        if !(dphi_m.is_finite() && dt_s.is_finite() && dt_s > 0.0) {
            return Err(SoleError::InvalidOptions(
                "dphi must be finite and dt positive",
            ));
        }
        let (phi_lo, phi_hi) = self.phi_range();
        let mut out = Vec::with_capacity(agents.len());
        for (agent, q) in agents.iter().enumerate() {
            let target = q.phi_m + dphi_m;
            let phi = target.clamp(phi_lo, phi_hi);
            let arrived = phi != target || (dphi_m != 0.0 && (phi == phi_lo || phi == phi_hi));
            let next = PlanningPoint { phi_m: phi, ..*q };
            let c = self.clearance_between(q, q.phi_m.clamp(phi_lo, phi_hi), phi)?;
            self.check_clearance(agent, &c)?;
            let f = self.forward(&next)?;
            let velocity_mps = if arrived {
                Point::new(0.0, 0.0)
            } else {
                f.d_dphi.scale(dphi_m / dt_s)
            };
            out.push(AgentMotion {
                planning: next,
                position: f.position,
                velocity_mps,
                arrived,
            });
        }
        Ok(out)
    }

    /// Stateless tick for a planner adapter: maps each agent's current world position to the
    /// planning plane, then [`advance`](Self::advance)s it. Errors name the agent.
    pub fn step(
        &self,
        positions: &[Point],
        dphi_m: f64,
        dt_s: f64,
    ) -> Result<Vec<AgentMotion>, SoleError> {
        let planning = positions
            .iter()
            .enumerate()
            .map(|(agent, &s)| self.locate_agent(agent, s))
            .collect::<Result<Vec<_>, _>>()?;
        self.advance(&planning, dphi_m, dt_s)
    }

    /// Evaluates channel `j`'s patch of cell `(i, k)` at local `(u, v)`, channel frame (tests).
    #[cfg(test)]
    fn eval_cell(&self, j: usize, i: usize, k: usize, u: f64, v: f64) -> (Point, Point, Point) {
        self.channels[j].eval(i, k, u, v)
    }
}

#[cfg(test)]
mod tests;
