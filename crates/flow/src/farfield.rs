//! Fast evaluation of a fixed [`Field`]: near bodies exactly, distant ones through one local
//! (Taylor) expansion per grid cell, with a rigorous truncation bound.
//!
//! Each tick every agent evaluates every body's multipole series, so a tick costs
//! `O(N * sum of orders)`. Between failures (SNCF) the field does not change, so the work that
//! depends only on the field can be done once: the plane (flow frame) is cut into square cells
//! of side `h`, and for a cell with centre `c` and circumradius `rho = h / sqrt 2` every body `k`
//! whose centre is at least `rho / q_max` from `c` (and whose disc is more than `rho` away) is
//! *far*. The far bodies' terms are analytic on the cell, and their sum is re-expanded about
//! `c`:
//!
//! `sum_m b_{k,m} (Z - Z_k)^-m = sum_n a_n (Z - c)^n`, with
//! `a_n = sum_k sum_m b_{k,m} (-1)^m C(m+n-1, n) (Z_k - c)^-(m+n)`.
//!
//! # Truncation bound
//!
//! With `zeta = Z - c`, `|zeta| <= rho`, `D_k = |Z_k - c|` and `q_k = rho / D_k <= q_max`, the
//! terms dropped beyond degree `p` are bounded term by term by the positive series
//! `|b_{k,m}| D_k^-m sum_{n>p} C(m+n-1, n) q_k^n` (and, for `f'`, by
//! `|b_{k,m}| D_k^-(m+1) sum_{n>p} n C(m+n-1, n) q_k^(n-1)`). The ratio of consecutive terms
//! of either series decreases with `n`, so each tail is at most its first term over one minus
//! the first ratio. A cell's degree is the smallest `p` whose summed bound is at most
//! [`FarFieldOptions::tolerance`] for both `f` (metres) and `f'` (dimensionless); a cell that
//! cannot meet it within [`FarFieldOptions::max_degree`] evaluates every body exactly. The
//! rounding of the Horner evaluation is of the order of `1e-16` of `sum |a_n| rho^n`, far below
//! any tolerance one would set.
//!
//! # What stays exact
//!
//! The uniform term and every near body are evaluated exactly, as [`Field::eval`] does. The
//! disc margin is the exact one over near bodies and, for the far ones, a lower bound per cell
//! (`(D_k - rho)^2 - (Delta_k - tol)^2 > 0`), so [`Eval::margin_sq`] from here is never larger
//! than the exact margin: every test that accepts a point or skips a step check on the margin
//! is at least as strict as with exact evaluation, and the exact segment check still decides
//! every step it does not skip.
//!
//! Cells are built on demand ([`FastField::prepare`]) and kept for as long as the field is the
//! same (checked each tick against the field's direction, bodies and coefficients, bit for
//! bit), so a steady tick builds nothing. The planner uses them from the second tick a field
//! is flown and solves to the Newton tolerance minus [`FarFieldOptions::tolerance`], so a
//! converged point is also converged in the exact field. Deterministic: a cell's content
//! depends only on the field and the cell's index (not on when or in which order it was
//! built), and cells are found through a dense index.

use crate::field::{C64, Eval, Field, Mag};

/// Settings of the fast evaluation; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FarFieldOptions {
    /// Use it at all.
    pub enabled: bool,
    /// Only for fields with at least this many multipole coefficients in total (below that
    /// the exact sum is as cheap as the expansion).
    pub min_coefficients: usize,
    /// Cell side `h`, metres, flow frame.
    pub cell_m: f64,
    /// Largest `q = rho / D` for a body to be far (dimensionless, in (0, 1)).
    pub max_ratio: f64,
    /// Bound on the truncation error of `f` (metres) and of `f'` (dimensionless) anywhere in
    /// a cell. The inverse map solves to the Newton tolerance minus this, so a converged point
    /// also meets the Newton tolerance in the exact field.
    pub tolerance: f64,
    /// Largest local expansion degree a cell may use.
    pub max_degree: usize,
    /// Most cells kept in the dense index (memory cap); points elsewhere are evaluated exactly.
    pub max_slots: usize,
}

impl Default for FarFieldOptions {
    /// On for fields with 80 or more coefficients (measured break-even: between 50 and 100); 1 m cells, `q_max = 0.5`, tolerance
    /// `1e-9` (a hundredth of the default Newton tolerance), degree at most 48, at most
    /// `2^20` cell slots.
    fn default() -> Self {
        FarFieldOptions {
            enabled: true,
            min_coefficients: 80,
            cell_m: 1.0,
            max_ratio: 0.5,
            tolerance: 1e-9,
            max_degree: 48,
            max_slots: 1 << 20,
        }
    }
}

/// One cell's data.
#[derive(Debug, Clone)]
struct Cell {
    /// Expansion centre, metres, flow frame.
    centre: C64,
    /// Bodies evaluated exactly, in index order.
    near: Vec<u32>,
    /// `a_0..=a_p` of the far bodies about `centre`.
    local: Vec<C64>,
    /// Lower bound of the far bodies' `margin_sq` over the cell, square metres.
    far_margin: f64,
    /// Truncation bounds reached for `f` (metres) and `f'`.
    bound_f: f64,
    bound_df: f64,
}

/// Cached cells of one field; see the module docs.
#[derive(Debug, Clone)]
pub struct FastField {
    opts: FarFieldOptions,
    /// What the cells were built from: direction and every coefficient and centre.
    key_theta: f64,
    key_coeffs: Vec<C64>,
    key_centres: Vec<(f64, f64)>,
    key_radii: Vec<f64>,
    key_uniform: f64,
    key_check: f64,
    /// Circumradius of a cell used in the bounds, metres.
    rho: f64,
    cells: Vec<Cell>,
    /// Dense index over cells `[ix0, ix0 + nx) x [iy0, iy0 + ny)`; `u32::MAX` = not built.
    ix0: i64,
    iy0: i64,
    nx: usize,
    ny: usize,
    slots: Vec<u32>,
}

/// A field and its cache, evaluated together.
#[derive(Debug, Clone, Copy)]
pub struct FastEval<'a> {
    /// The exact field.
    pub field: &'a Field,
    /// Its cells.
    pub fast: &'a FastField,
}

/// Something that gives `f`, `f'` and the disc margin at a point (flow frame, metres).
pub trait Evaluate {
    /// At one point.
    fn eval(&self, z: C64) -> Eval;
    /// At every point of `zs`, into `out` (cleared first).
    fn eval_many(&self, zs: &[C64], out: &mut Vec<Eval>);
}

impl Evaluate for Field {
    #[inline]
    fn eval(&self, z: C64) -> Eval {
        Field::eval(self, z)
    }
    fn eval_many(&self, zs: &[C64], out: &mut Vec<Eval>) {
        Field::eval_many(self, zs, out)
    }
}

impl Evaluate for FastEval<'_> {
    #[inline]
    fn eval(&self, z: C64) -> Eval {
        self.fast.eval(self.field, z)
    }
    fn eval_many(&self, zs: &[C64], out: &mut Vec<Eval>) {
        out.clear();
        out.extend(zs.iter().map(|&z| self.fast.eval(self.field, z)));
    }
}

impl FastField {
    /// An empty cache for `field`, or `None` when the options say not to use one (disabled,
    /// too few coefficients, or settings out of range).
    pub fn new(field: &Field, opts: &FarFieldOptions) -> Option<FastField> {
        let ok = opts.enabled
            && field.coeffs().len() >= opts.min_coefficients.max(1)
            && opts.cell_m.is_finite()
            && opts.cell_m > 0.0
            && opts.max_ratio > 0.0
            && opts.max_ratio < 1.0
            && opts.tolerance > 0.0;
        if !ok {
            return None;
        }
        Some(FastField {
            opts: *opts,
            key_theta: field.theta(),
            key_coeffs: field.coeffs().to_vec(),
            key_centres: field
                .bodies()
                .iter()
                .map(|b| (b.centre.re, b.centre.im))
                .collect(),
            key_radii: field.bodies().iter().map(|b| b.radius).collect(),
            key_uniform: field.uniform_speed(),
            key_check: field.check_tolerance(),
            // A hair over h / sqrt 2, so rounding in the cell assignment stays inside the bound.
            rho: opts.cell_m * std::f64::consts::FRAC_1_SQRT_2 * (1.0 + 1e-9),
            cells: Vec::new(),
            ix0: 0,
            iy0: 0,
            nx: 0,
            ny: 0,
            slots: Vec::new(),
        })
    }

    /// Whether the cells were built from exactly this field (direction, uniform speed, check
    /// tolerance, and every body's centre, radius and coefficients, bit for bit).
    pub fn matches(&self, field: &Field) -> bool {
        self.key_theta.to_bits() == field.theta().to_bits()
            && self.key_uniform.to_bits() == field.uniform_speed().to_bits()
            && self.key_check.to_bits() == field.check_tolerance().to_bits()
            && self.key_radii.len() == field.bodies().len()
            && self
                .key_radii
                .iter()
                .zip(field.bodies())
                .all(|(r, b)| r.to_bits() == b.radius.to_bits())
            && self.key_coeffs.len() == field.coeffs().len()
            && self.key_centres.len() == field.bodies().len()
            && self
                .key_coeffs
                .iter()
                .zip(field.coeffs())
                .all(|(a, b)| a.re.to_bits() == b.re.to_bits() && a.im.to_bits() == b.im.to_bits())
            && self.key_centres.iter().zip(field.bodies()).all(|(a, b)| {
                a.0.to_bits() == b.centre.re.to_bits() && a.1.to_bits() == b.centre.im.to_bits()
            })
    }

    /// The tolerance the bounds meet (see [`FarFieldOptions::tolerance`]).
    pub fn tolerance(&self) -> f64 {
        self.opts.tolerance
    }

    /// Cells built so far.
    pub fn cell_count(&self) -> usize {
        self.cells.len()
    }

    /// Mean expansion degree and mean number of exactly evaluated bodies over the built
    /// cells (zeros with none), for diagnostics.
    pub fn mean_degree_and_near(&self) -> (f64, f64) {
        let n = self.cells.len().max(1) as f64;
        let deg: usize = self
            .cells
            .iter()
            .map(|c| c.local.len().saturating_sub(1))
            .sum();
        let near: usize = self.cells.iter().map(|c| c.near.len()).sum();
        (deg as f64 / n, near as f64 / n)
    }

    /// Largest truncation bounds (for `f`, metres, and `f'`) over the built cells.
    pub fn worst_bounds(&self) -> (f64, f64) {
        self.cells.iter().fold((0.0f64, 0.0f64), |(a, b), c| {
            (a.max(c.bound_f), b.max(c.bound_df))
        })
    }

    fn index(&self, z: C64) -> Option<(i64, i64)> {
        let h = self.opts.cell_m;
        let (fx, fy) = ((z.re / h).floor(), (z.im / h).floor());
        // Far beyond any arena: no cell (exact evaluation).
        if !(fx.abs() < 1e9 && fy.abs() < 1e9) {
            return None;
        }
        Some((fx as i64, fy as i64))
    }

    fn slot(&self, ix: i64, iy: i64) -> Option<usize> {
        let (dx, dy) = (ix - self.ix0, iy - self.iy0);
        if dx < 0 || dy < 0 || dx as usize >= self.nx || dy as usize >= self.ny {
            return None;
        }
        Some(dy as usize * self.nx + dx as usize)
    }

    fn cell_of(&self, z: C64) -> Option<&Cell> {
        let (ix, iy) = self.index(z)?;
        let s = self.slot(ix, iy)?;
        let c = *self.slots.get(s)?;
        self.cells.get(c as usize)
    }

    /// Build the cells containing `points` (flow frame) that are not built yet.
    pub fn prepare(&mut self, field: &Field, points: impl IntoIterator<Item = C64>) {
        for z in points {
            let Some((ix, iy)) = self.index(z) else {
                continue;
            };
            if self.slot(ix, iy).is_none() && !self.grow(ix, iy) {
                continue;
            }
            let Some(s) = self.slot(ix, iy) else { continue };
            if self.slots[s] != u32::MAX {
                continue;
            }
            let h = self.opts.cell_m;
            let centre = C64::new((ix as f64 + 0.5) * h, (iy as f64 + 0.5) * h);
            let cell = build_cell(field, centre, self.rho, &self.opts);
            self.slots[s] = self.cells.len() as u32;
            self.cells.push(cell);
        }
    }

    /// Widen the index to hold cell `(ix, iy)`; false when that would pass the slot cap.
    fn grow(&mut self, ix: i64, iy: i64) -> bool {
        let (x0, y0, x1, y1) = if self.nx == 0 {
            (ix, iy, ix + 1, iy + 1)
        } else {
            (
                self.ix0.min(ix),
                self.iy0.min(iy),
                (self.ix0 + self.nx as i64).max(ix + 1),
                (self.iy0 + self.ny as i64).max(iy + 1),
            )
        };
        // Some slack each way, so a moving formation does not regrow every tick.
        let pad = 4;
        let (x0, y0, x1, y1) = (x0 - pad, y0 - pad, x1 + pad, y1 + pad);
        let (nx, ny) = ((x1 - x0) as usize, (y1 - y0) as usize);
        if nx.saturating_mul(ny) > self.opts.max_slots {
            return false;
        }
        let mut slots = vec![u32::MAX; nx * ny];
        for jy in 0..self.ny {
            for jx in 0..self.nx {
                let (gx, gy) = (self.ix0 + jx as i64, self.iy0 + jy as i64);
                let to = (gy - y0) as usize * nx + (gx - x0) as usize;
                slots[to] = self.slots[jy * self.nx + jx];
            }
        }
        self.slots = slots;
        self.ix0 = x0;
        self.iy0 = y0;
        self.nx = nx;
        self.ny = ny;
        true
    }

    /// `f`, `f'` and a lower bound of the disc margin at `z` (flow frame, metres): within
    /// [`FastField::tolerance`] of [`Field::eval`] in a built cell, exactly it elsewhere.
    #[inline]
    pub fn eval(&self, field: &Field, z: C64) -> Eval {
        let Some(cell) = self.cell_of(z) else {
            return field.eval(z);
        };
        let u0 = field.uniform_speed();
        let zeta = z - cell.centre;
        // Horner for s = sum a_n zeta^n and its derivative t.
        let mut s = C64::new(0.0, 0.0);
        let mut t = C64::new(0.0, 0.0);
        for a in cell.local.iter().rev() {
            t = t * zeta + s;
            s = s * zeta + a;
        }
        let mut e = Eval {
            f: z * u0 + s,
            df: C64::new(u0, 0.0) + t,
            margin_sq: cell.far_margin,
        };
        for &k in &cell.near {
            field.add_body(k as usize, z, &mut e);
        }
        e
    }
}

/// The local expansion of every far body about `centre`, and the near list.
fn build_cell(field: &Field, centre: C64, rho: f64, opts: &FarFieldOptions) -> Cell {
    let bodies = field.bodies();
    let check = field.check_tolerance();
    let max_p = opts.max_degree.max(1);
    let mut near = Vec::new();
    let mut far: Vec<(usize, C64)> = Vec::new();
    let mut far_margin = f64::INFINITY;
    // Per far (body, order m): |b| D^-m, q and m, for the bound.
    let mut terms: Vec<(f64, f64, usize)> = Vec::new();
    for (k, b) in bodies.iter().enumerate() {
        let delta = b.centre - centre;
        let d = delta.mag();
        let q = rho / d;
        let is_far = d.is_finite() && q <= opts.max_ratio && d - rho > b.radius;
        if !is_far {
            near.push(k as u32);
            continue;
        }
        let r = (b.radius - check).max(0.0);
        far_margin = far_margin.min((d - rho) * (d - rho) - r * r);
        far.push((k, delta.inv()));
        let mut dm = 1.0;
        for (mi, bm) in field.body_coeffs(k).iter().enumerate() {
            dm /= d;
            terms.push((bm.mag() * dm, q, mi + 1));
        }
    }
    let Some((p, bound_f, bound_df)) = choose_degree(&terms, rho, opts.tolerance, max_p) else {
        // Too close for any degree allowed: every body exact.
        return Cell {
            centre,
            near: (0..bodies.len() as u32).collect(),
            local: Vec::new(),
            far_margin: f64::INFINITY,
            bound_f: 0.0,
            bound_df: 0.0,
        };
    };
    let mut local = vec![C64::new(0.0, 0.0); p + 1];
    let orders = far
        .iter()
        .map(|&(k, _)| field.body_coeffs(k).len())
        .max()
        .unwrap_or(0);
    // inv^j for j = 0..=P + p, and C(m+n-1, n) for every m and n, shared by all bodies.
    let mut pw = vec![C64::new(1.0, 0.0); orders + p + 1];
    let mut binom = vec![1.0f64; orders * (p + 1)];
    for m in 1..=orders {
        for n in 1..=p {
            let i = (m - 1) * (p + 1) + n;
            binom[i] = binom[i - 1] * (m + n - 1) as f64 / n as f64;
        }
    }
    for &(k, inv) in &far {
        for j in 1..pw.len() {
            pw[j] = pw[j - 1] * inv;
        }
        for (mi, bm) in field.body_coeffs(k).iter().enumerate() {
            let m = mi + 1;
            // b_m (-1)^m C(m+n-1, n) inv^(m+n)
            let b = if m % 2 == 1 { -bm } else { *bm };
            let row = &binom[mi * (p + 1)..(mi + 1) * (p + 1)];
            for ((an, c), w) in local.iter_mut().zip(row).zip(&pw[m..]) {
                *an += (b * *c) * w;
            }
        }
    }
    Cell {
        centre,
        near,
        local,
        far_margin,
        bound_f,
        bound_df,
    }
}

/// Smallest degree `p <= max_p` whose truncation bounds for `f` (metres) and `f'` over a cell
/// of circumradius `rho` are both at most `tol`, with those bounds; `terms` holds
/// `(|b_{k,m}| D_k^-m, q_k, m)`. The bound of every term decreases with `p` (its first
/// dropped term shrinks by the ratio, and the ratio too), so bisection finds the smallest.
fn choose_degree(
    terms: &[(f64, f64, usize)],
    rho: f64,
    tol: f64,
    max_p: usize,
) -> Option<(usize, f64, f64)> {
    let meets = |p: usize| {
        let (f, d) = tail_bounds(terms, p, rho);
        (f <= tol && d <= tol).then_some((p, f, d))
    };
    let mut best = meets(max_p)?;
    let (mut lo, mut hi) = (0usize, max_p);
    // Invariant: hi meets the tolerance; every degree below lo does not.
    while lo < hi {
        let mid = lo + (hi - lo) / 2;
        match meets(mid) {
            Some(found) => {
                best = found;
                hi = mid;
            }
            None => lo = mid + 1,
        }
    }
    if best.0 != hi {
        best = meets(hi)?;
    }
    Some(best)
}

/// Bounds on the dropped terms beyond degree `p` for `f` (metres) and `f'` over a cell of
/// circumradius `rho`; see the module docs. Each term's tail is at most its first term over
/// one minus the first ratio; a hair of headroom covers the rounding of the bound itself.
fn tail_bounds(terms: &[(f64, f64, usize)], p: usize, rho: f64) -> (f64, f64) {
    let mut bf = 0.0;
    let mut bd = 0.0;
    let n = p + 1;
    let nf = n as f64;
    for &(w, q, m) in terms {
        if w == 0.0 {
            continue;
        }
        let mf = m as f64;
        let rf = q * (mf + nf) / (nf + 1.0);
        let rd = q * (mf + nf) / nf;
        if rf >= 1.0 || rd >= 1.0 {
            return (f64::INFINITY, f64::INFINITY);
        }
        // C(m+n-1, n) = C(m+n-1, m-1): m - 1 factors.
        let mut c = 1.0f64;
        for i in 1..m {
            c = c * (n + i) as f64 / i as f64;
        }
        let qn1 = q.powi(p as i32);
        bf += w * c * qn1 * q / (1.0 - rf);
        bd += w * (q / rho) * nf * c * qn1 / (1.0 - rd);
    }
    (bf * (1.0 + 1e-12), bd * (1.0 + 1e-12))
}

/// `C(n, k)` as a float, for the tests.
#[cfg(test)]
fn binomial(n: usize, k: usize) -> f64 {
    let k = if k > n { return 0.0 } else { k.min(n - k) };
    let mut c = 1.0f64;
    for i in 0..k {
        c = c * (n - i) as f64 / (i + 1) as f64;
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::{Disc, FieldOptions};
    use proptest::prelude::*;

    fn opts(cell_m: f64, tolerance: f64) -> FarFieldOptions {
        FarFieldOptions {
            min_coefficients: 0,
            cell_m,
            tolerance,
            ..FarFieldOptions::default()
        }
    }

    /// A 2 m grid of 0.4 m discs, `side` by `side`, as in the benchmarks.
    fn grid(side: usize) -> Vec<Disc> {
        (0..side * side)
            .map(|k| Disc {
                centre: C64::new(2.0 * (k % side) as f64, 2.0 * (k / side) as f64),
                radius: 0.4,
            })
            .collect()
    }

    /// Points on a fine lattice over the grid, outside every disc.
    fn probes(field: &Field, lo: f64, hi: f64) -> Vec<C64> {
        let n = 61;
        let mut out = Vec::new();
        for i in 0..n {
            for j in 0..n {
                let s = (hi - lo) / (n - 1) as f64;
                let z = field.to_frame(C64::new(lo + s * i as f64, lo + s * j as f64 + 0.013));
                if field.containing_body(z).is_none() {
                    out.push(z);
                }
            }
        }
        out
    }

    fn worst_error(field: &Field, fast: &FastField, zs: &[C64]) -> (f64, f64) {
        zs.iter().fold((0.0f64, 0.0f64), |(ef, ed), &z| {
            let (a, b) = (field.eval(z), fast.eval(field, z));
            assert!(
                b.margin_sq <= a.margin_sq + 1e-12,
                "{z}: margin not a lower bound"
            );
            (ef.max((a.f - b.f).mag()), ed.max((a.df - b.df).mag()))
        })
    }

    #[test]
    fn grid_field_matches_exact_within_the_bound() {
        let field = Field::build(0.3, &grid(6), &FieldOptions::default()).unwrap();
        let zs = probes(&field, -1.5, 11.5);
        for (cell_m, tol) in [(1.0, 1e-9), (0.5, 1e-11), (2.0, 1e-6)] {
            let mut fast = FastField::new(&field, &opts(cell_m, tol)).unwrap();
            fast.prepare(&field, zs.iter().copied());
            let (bf, bd) = fast.worst_bounds();
            assert!(bf <= tol && bd <= tol, "{bf} {bd}");
            // Some cells really use an expansion (else this tests nothing).
            let expanded = fast.cells.iter().filter(|c| !c.local.is_empty()).count();
            assert!(
                expanded * 2 > fast.cell_count(),
                "{expanded} of {}",
                fast.cell_count()
            );
            let (ef, ed) = worst_error(&field, &fast, &zs);
            assert!(
                ef <= tol + 1e-13 && ed <= tol + 1e-13,
                "{cell_m} m: {ef:e} {ed:e}"
            );
        }
    }

    #[test]
    fn a_loose_tolerance_shows_a_real_but_bounded_error() {
        let field = Field::build(0.0, &grid(5), &FieldOptions::default()).unwrap();
        let zs = probes(&field, -1.0, 9.0);
        let mut fast = FastField::new(&field, &opts(1.0, 1e-3)).unwrap();
        fast.prepare(&field, zs.iter().copied());
        let (ef, ed) = worst_error(&field, &fast, &zs);
        assert!(ef > 1e-7, "the truncation is visible: {ef:e}");
        assert!(ef <= 1e-3 && ed <= 1e-3, "{ef:e} {ed:e}");
    }

    #[test]
    fn cells_do_not_depend_on_the_order_they_were_built_in() {
        let field = Field::build(0.7, &grid(4), &FieldOptions::default()).unwrap();
        let zs = probes(&field, -1.0, 7.0);
        let mut a = FastField::new(&field, &opts(1.0, 1e-9)).unwrap();
        let mut b = a.clone();
        a.prepare(&field, zs.iter().copied());
        b.prepare(&field, zs.iter().rev().copied());
        for &z in &zs {
            let (x, y) = (a.eval(&field, z), b.eval(&field, z));
            assert_eq!(x.f.re.to_bits(), y.f.re.to_bits());
            assert_eq!(x.f.im.to_bits(), y.f.im.to_bits());
            assert_eq!(x.df.re.to_bits(), y.df.re.to_bits());
            assert_eq!(x.df.im.to_bits(), y.df.im.to_bits());
            assert_eq!(x.margin_sq.to_bits(), y.margin_sq.to_bits());
        }
    }

    #[test]
    fn a_cache_knows_its_field_and_small_fields_get_none() {
        let field = Field::build(0.0, &grid(3), &FieldOptions::default()).unwrap();
        let fast = FastField::new(&field, &opts(1.0, 1e-9)).unwrap();
        assert!(fast.matches(&field));
        let mut moved = grid(3);
        moved[4].centre += C64::new(1e-9, 0.0);
        let other = Field::build(0.0, &moved, &FieldOptions::default()).unwrap();
        assert!(!fast.matches(&other));
        let turned = Field::build(1e-12, &grid(3), &FieldOptions::default()).unwrap();
        assert!(!fast.matches(&turned));
        let stricter = FieldOptions {
            check_tolerance_m: 0.0,
            ..FieldOptions::default()
        };
        let checked = Field::build(0.0, &grid(3), &stricter).unwrap();
        assert!(!fast.matches(&checked));
        let one = Field::build(0.0, &grid(1), &FieldOptions::default()).unwrap();
        assert!(FastField::new(&one, &FarFieldOptions::default()).is_none());
        let off = FarFieldOptions {
            enabled: false,
            ..opts(1.0, 1e-9)
        };
        assert!(FastField::new(&field, &off).is_none());
    }

    #[test]
    fn points_outside_built_cells_are_exact() {
        let field = Field::build(0.0, &grid(3), &FieldOptions::default()).unwrap();
        let fast = FastField::new(&field, &opts(1.0, 1e-9)).unwrap();
        let z = C64::new(1.0, 1.0);
        assert_eq!(fast.eval(&field, z), field.eval(z));
    }

    #[test]
    fn chosen_degree_is_the_smallest_meeting_the_bound() {
        let rho = 0.7;
        let terms: Vec<(f64, f64, usize)> = (0..60)
            .map(|k| {
                let q = 0.05 + 0.45 * ((k * 37 % 60) as f64 / 59.0);
                (0.16 * 0.9f64.powi(k as i32 % 7), q, 1 + k % 5)
            })
            .collect();
        for tol in [1e-3, 1e-6, 1e-9, 1e-12] {
            let (p, bf, bd) = choose_degree(&terms, rho, tol, 200).unwrap();
            assert!(bf <= tol && bd <= tol);
            let (lf, ld) = tail_bounds(&terms, p.saturating_sub(1), rho);
            assert!(p == 0 || lf > tol || ld > tol, "{p}: {lf} {ld}");
            // The shortcut binomial and power agree with the textbook forms.
            let (w, q, m) = terms[7];
            let n = p + 1;
            let t = w * binomial(m + n - 1, n) * q.powi(n as i32)
                / (1.0 - q * (m + n) as f64 / (n + 1) as f64);
            let (one, _) = tail_bounds(&terms[7..8], p, rho);
            assert!((one - t).abs() <= 3e-12 * t, "{one} {t}");
        }
        assert!(choose_degree(&terms, rho, 1e-30, 20).is_none());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// Random discs (radii 0.15-0.5 m in a 12 m square; close ones merge), direction,
        /// cell size and tolerance: the fast evaluation is within the tolerance of the exact
        /// one at random points outside the discs, and its margin never exceeds the exact one.
        #[test]
        fn fast_matches_exact_on_random_fields(
            raw in prop::collection::vec((0.0f64..12.0, 0.0f64..12.0, 0.15f64..0.5), 2..30),
            theta in -3.2f64..3.2,
            cell_m in 0.3f64..2.5,
            tol_exp in 6i32..12,
            pts in prop::collection::vec((-2.0f64..14.0, -2.0f64..14.0), 40),
        ) {
            let discs: Vec<Disc> = raw
                .iter()
                .map(|&(x, y, r)| Disc { centre: C64::new(x, y), radius: r })
                .collect();
            let Ok(field) = Field::build(theta, &discs, &FieldOptions::default()) else {
                return Ok(());
            };
            let tol = 10f64.powi(-tol_exp);
            let mut fast = FastField::new(&field, &opts(cell_m, tol)).unwrap();
            let zs: Vec<C64> = pts
                .iter()
                .map(|&(x, y)| field.to_frame(C64::new(x, y)))
                .filter(|&z| field.clearance(z) > 1e-3)
                .collect();
            fast.prepare(&field, zs.iter().copied());
            for &z in &zs {
                let (a, b) = (field.eval(z), fast.eval(&field, z));
                // Rounding of the sums themselves, relative to their size.
                let slack = 1e-13 * (1.0 + a.f.mag() + a.df.mag());
                prop_assert!((a.f - b.f).mag() <= tol + slack, "{} f {:e}", z, (a.f - b.f).mag());
                prop_assert!((a.df - b.df).mag() <= tol + slack, "{} df {:e}", z, (a.df - b.df).mag());
                prop_assert!(b.margin_sq <= a.margin_sq + 1e-12);
                prop_assert_eq!(a.margin_sq < 0.0, b.margin_sq < 0.0);
            }
        }
    }
}
