//! Rows of obstacles and the navigable channels between them (the paper's Eq. `nj`), with their
//! boundaries (notes §2.9).
//!
//! Channel `j` spans the planning rectangle `S_j = [Xmin, Xmax] x [Ybar_j, Ybar_{j+1}]` with
//! `Ybar_0 = Ymin` and `Ybar_{no+1} = Ymax`. Its physical boundaries, in the channel frame:
//! - bottom: `Y = Ybar_j`, raised over the upper envelope of row `j`'s inflated obstacles;
//! - top: `Y = Ybar_{j+1}`, lowered under the lower envelope of row `j+1`'s inflated obstacles;
//! - left and right: `X = Xmin` and `X = Xmax`.
//!
//! The first channel's bottom is the arena edge `Y = Ymin` and the last channel's top is
//! `Y = Ymax`, both straight. The arena edges are *not* inflated: the arena is taken to be the
//! space the agents may fly in already (shrink it by the margin if walls are real).
//!
//! The boundaries are polylines through the `p` boundary nodes at `X_i = Xmin + i dX`. So that
//! the polyline never cuts into an inflated obstacle between two nodes, the bottom node `i` takes
//! the *highest* envelope value over `[X_{i-1}, X_{i+1}]` (the top node the lowest): each chord
//! then stays on or outside the inflated shape (conservative), and a channel whose top and
//! bottom nodes never meet is open all along.

use super::obstacles::Body;
use super::{Point, SoleError};

/// The rectangular motion space `P`, metres, in the channel frame (the world frame rotated by
/// `theta`: `X = x cos theta + y sin theta`, `Y = y cos theta - x sin theta`). With `theta = 0` it
/// is the world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Arena {
    /// Smallest X, metres, channel frame.
    pub x_min_m: f64,
    /// Largest X, metres, channel frame.
    pub x_max_m: f64,
    /// Smallest Y, metres, channel frame.
    pub y_min_m: f64,
    /// Largest Y, metres, channel frame.
    pub y_max_m: f64,
}

impl Arena {
    /// The arena `[x_min, x_max] x [y_min, y_max]`, metres, channel frame.
    pub fn new(x_min_m: f64, x_max_m: f64, y_min_m: f64, y_max_m: f64) -> Self {
        Arena {
            x_min_m,
            x_max_m,
            y_min_m,
            y_max_m,
        }
    }

    pub(crate) fn validate(&self) -> Result<(), SoleError> {
        let finite = [self.x_min_m, self.x_max_m, self.y_min_m, self.y_max_m]
            .iter()
            .all(|v| v.is_finite());
        if !finite || !(self.x_max_m > self.x_min_m) || !(self.y_max_m > self.y_min_m) {
            return Err(SoleError::InvalidArena);
        }
        Ok(())
    }
}

/// How obstacles are grouped into rows `O_1..O_no`.
#[derive(Clone, Debug, PartialEq)]
pub enum Rows {
    /// Rows found from the obstacles' centroid ordinates (channel frame): sorted, and a new row
    /// starts wherever two consecutive ordinates differ by more than `tolerance_m` (single
    /// linkage). A row's `Ybar` is the mean of its members' centroid ordinates.
    Auto {
        /// Largest gap between consecutive centroid ordinates within one row, metres.
        tolerance_m: f64,
    },
    /// Rows given by their ordinates; each obstacle joins the nearest row, and must lie within
    /// `tolerance_m` of it.
    Explicit {
        /// Row ordinates `Ybar_j`, metres, channel frame, strictly increasing, inside the arena.
        ordinates_m: Vec<f64>,
        /// Largest accepted distance of an obstacle's centroid ordinate from its row, metres.
        tolerance_m: f64,
    },
}

impl Default for Rows {
    /// Automatic rows with a 5 cm tolerance.
    fn default() -> Self {
        Rows::Auto { tolerance_m: 0.05 }
    }
}

/// Rows and the obstacles' membership.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct RowAssignment {
    /// `Ybar_1..Ybar_no`, metres, channel frame, strictly increasing.
    pub ordinates: Vec<f64>,
    /// Row index (0-based, so obstacle `k` is in row `O_{row[k] + 1}`) of every obstacle.
    pub row_of: Vec<usize>,
}

pub(crate) fn assign_rows(
    rows: &Rows,
    bodies: &[Body],
    arena: &Arena,
) -> Result<RowAssignment, SoleError> {
    let cy: Vec<f64> = bodies.iter().map(|b| b.centroid().y).collect();
    let assignment = match rows {
        Rows::Auto { tolerance_m } => {
            if !(tolerance_m.is_finite() && *tolerance_m >= 0.0) {
                return Err(SoleError::InvalidOptions(
                    "row tolerance must be finite and >= 0",
                ));
            }
            let mut order: Vec<usize> = (0..bodies.len()).collect();
            order.sort_by(|&a, &b| cy[a].total_cmp(&cy[b]).then(a.cmp(&b)));
            let mut row_of = vec![0; bodies.len()];
            let mut ordinates = Vec::new();
            let mut members: Vec<usize> = Vec::new();
            let flush = |members: &mut Vec<usize>, ordinates: &mut Vec<f64>| {
                if !members.is_empty() {
                    let mean = members.iter().map(|&k| cy[k]).sum::<f64>() / members.len() as f64;
                    ordinates.push(mean);
                    members.clear();
                }
            };
            let mut last = f64::NEG_INFINITY;
            for &k in &order {
                if cy[k] - last > *tolerance_m {
                    flush(&mut members, &mut ordinates);
                }
                row_of[k] = ordinates.len();
                members.push(k);
                last = cy[k];
            }
            flush(&mut members, &mut ordinates);
            RowAssignment { ordinates, row_of }
        }
        Rows::Explicit {
            ordinates_m,
            tolerance_m,
        } => {
            if !(tolerance_m.is_finite() && *tolerance_m >= 0.0) {
                return Err(SoleError::InvalidOptions(
                    "row tolerance must be finite and >= 0",
                ));
            }
            let mut row_of = Vec::with_capacity(bodies.len());
            for (k, &y) in cy.iter().enumerate() {
                let nearest = ordinates_m
                    .iter()
                    .enumerate()
                    .min_by(|a, b| (a.1 - y).abs().total_cmp(&(b.1 - y).abs()));
                match nearest {
                    Some((j, &yb)) if (yb - y).abs() <= *tolerance_m => row_of.push(j),
                    _ => {
                        return Err(SoleError::ObstacleOffRow {
                            obstacle: k,
                            centroid_y_m: y,
                        });
                    }
                }
            }
            RowAssignment {
                ordinates: ordinates_m.clone(),
                row_of,
            }
        }
    };
    let ys = &assignment.ordinates;
    let inside = ys
        .iter()
        .all(|&y| y.is_finite() && y > arena.y_min_m && y < arena.y_max_m);
    let increasing = ys.windows(2).all(|w| w[1] > w[0]);
    if !inside || !increasing {
        return Err(SoleError::InvalidRows);
    }
    Ok(assignment)
}

/// The boundary nodes of one channel, channel frame.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ChannelBounds {
    /// Planning-plane ordinate of the bottom boundary (`Ybar_j`), metres.
    pub psi_min: f64,
    /// Planning-plane ordinate of the top boundary (`Ybar_{j+1}`), metres.
    pub psi_max: f64,
    /// Node abscissae `X_i` (also `phi_i`), metres.
    pub x: Vec<f64>,
    /// Bottom boundary ordinate at each `X_i`, metres.
    pub bottom: Vec<f64>,
    /// Top boundary ordinate at each `X_i`, metres.
    pub top: Vec<f64>,
}

impl ChannelBounds {
    /// Boundary node `(i, k)` of a `p x n` grid (only meaningful for boundary nodes): bottom and
    /// top follow `X = phi`, left and right are spaced uniformly in Y.
    pub(crate) fn boundary_node(&self, i: usize, k: usize, n: usize) -> Point {
        let p = self.x.len();
        if k == 0 {
            Point::new(self.x[i], self.bottom[i])
        } else if k == n - 1 {
            Point::new(self.x[i], self.top[i])
        } else {
            let col = if i == 0 { 0 } else { p - 1 };
            let t = k as f64 / (n - 1) as f64;
            Point::new(
                self.x[col],
                self.bottom[col] + t * (self.top[col] - self.bottom[col]),
            )
        }
    }
}

/// Builds the boundaries of the `no + 1` channels with `p` nodes along X, inflating obstacles by
/// `inflation`; a channel narrower than `min_height` anywhere is reported as pinched.
pub(crate) fn channel_bounds(
    arena: &Arena,
    rows: &RowAssignment,
    bodies: &[Body],
    inflation: f64,
    p: usize,
    min_height: f64,
) -> Result<Vec<ChannelBounds>, SoleError> {
    let no = rows.ordinates.len();
    let dx = (arena.x_max_m - arena.x_min_m) / (p - 1) as f64;
    let x: Vec<f64> = (0..p)
        .map(|i| {
            if i == p - 1 {
                arena.x_max_m
            } else {
                arena.x_min_m + i as f64 * dx
            }
        })
        .collect();
    // Interval of influence of node i: its adjacent cells.
    let span = |i: usize| (x[i.saturating_sub(1)], x[(i + 1).min(p - 1)]);
    // Envelope of row r on side `side` (+1: over it, -1: under it), defaulting to `base`.
    let row_envelope = |r: usize, side: f64, base: f64| -> Vec<f64> {
        (0..p)
            .map(|i| {
                let (a, b) = span(i);
                let mut v = base;
                for (body, _) in bodies.iter().zip(&rows.row_of).filter(|(_, rr)| **rr == r) {
                    if let Some(e) = body.envelope_extreme_over(a, b, inflation, side) {
                        v = if side > 0.0 { v.max(e) } else { v.min(e) };
                    }
                }
                v
            })
            .collect()
    };
    let mut out = Vec::with_capacity(no + 1);
    for j in 0..=no {
        let psi_min = if j == 0 {
            arena.y_min_m
        } else {
            rows.ordinates[j - 1]
        };
        let psi_max = if j == no {
            arena.y_max_m
        } else {
            rows.ordinates[j]
        };
        let bottom = if j == 0 {
            vec![psi_min; p]
        } else {
            row_envelope(j - 1, 1.0, psi_min)
        };
        let top = if j == no {
            vec![psi_max; p]
        } else {
            row_envelope(j, -1.0, psi_max)
        };
        for i in 0..p {
            let height = top[i] - bottom[i];
            if !(height >= min_height) {
                return Err(SoleError::PinchedChannel {
                    channel: j,
                    x_m: x[i],
                    height_m: height,
                });
            }
        }
        out.push(ChannelBounds {
            psi_min,
            psi_max,
            x: x.clone(),
            bottom,
            top,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::super::{Frame, Obstacle};
    use super::*;

    fn bodies(obs: &[Obstacle]) -> Vec<Body> {
        let f = Frame::new(0.0);
        obs.iter()
            .enumerate()
            .map(|(k, o)| o.to_body(k, &f).expect("valid"))
            .collect()
    }

    fn rect(x: f64, y: f64, w: f64, h: f64) -> Obstacle {
        Obstacle::Rectangle {
            centre: Point::new(x, y),
            half_width_m: w,
            half_height_m: h,
        }
    }

    #[test]
    fn rows_are_found_from_centroids() {
        let arena = Arena::new(-2.5, 2.5, -2.5, 2.5);
        let b = bodies(&[
            rect(0.0, 1.10, 0.1, 0.1),
            rect(1.0, -1.15, 0.1, 0.1),
            rect(-1.0, -1.14, 0.1, 0.1),
            rect(0.5, -0.2, 0.1, 0.1),
        ]);
        let r = assign_rows(&Rows::Auto { tolerance_m: 0.05 }, &b, &arena).expect("rows");
        assert_eq!(r.row_of, vec![2, 0, 0, 1]);
        assert!((r.ordinates[0] + 1.145).abs() < 1e-12);
        assert_eq!(r.ordinates[1..], [-0.2, 1.1]);
        let e = assign_rows(
            &Rows::Explicit {
                ordinates_m: vec![-1.15, -0.2, 1.1],
                tolerance_m: 0.02,
            },
            &b,
            &arena,
        )
        .expect("rows");
        assert_eq!(e.row_of, vec![2, 0, 0, 1]);
        let off = assign_rows(
            &Rows::Explicit {
                ordinates_m: vec![-1.15, 1.1],
                tolerance_m: 0.02,
            },
            &b,
            &arena,
        );
        assert!(matches!(
            off,
            Err(SoleError::ObstacleOffRow { obstacle: 3, .. })
        ));
    }

    #[test]
    fn boundaries_detour_conservatively() {
        let arena = Arena::new(-1.0, 1.0, -1.0, 1.0);
        let b = bodies(&[Obstacle::Circle {
            centre: Point::new(0.013, 0.0),
            radius_m: 0.2,
        }]);
        let r = assign_rows(&Rows::default(), &b, &arena).expect("rows");
        let m = 0.1;
        let ch = channel_bounds(&arena, &r, &b, m, 41, 0.01).expect("open");
        assert_eq!(ch.len(), 2);
        assert_eq!(ch[0].bottom, vec![-1.0; 41]);
        assert_eq!(ch[1].top, vec![1.0; 41]);
        // Every chord of the boundary stays outside the inflated disc (distance >= r + m).
        for (c, side) in [(&ch[1].bottom, 1.0), (&ch[0].top, -1.0)] {
            for i in 0..40 {
                for s in 0..=50 {
                    let t = f64::from(s) / 50.0;
                    let x = ch[0].x[i] + t * (ch[0].x[i + 1] - ch[0].x[i]);
                    let y = c[i] + t * (c[i + 1] - c[i]);
                    let d = b[0].signed_distance(Point::new(x, y));
                    let on_line = (y - 0.0).abs() < 1e-15;
                    assert!(d >= m - 1e-12 || on_line, "side {side} x {x} y {y} d {d}");
                }
            }
        }
        let peak = ch[1].bottom.iter().cloned().fold(f64::MIN, f64::max);
        assert!((peak - 0.3).abs() < 1e-12);
    }

    #[test]
    fn pinched_channel_names_channel_and_x() {
        let arena = Arena::new(-2.5, 2.5, -2.5, 2.5);
        // A tall block in the row at 0 reaching down past the row at -1.
        let b = bodies(&[
            rect(-1.0, -1.0, 0.2, 0.2),
            rect(1.0, 0.0, 0.2, 0.95),
            rect(-1.0, 0.0, 0.2, 0.2),
        ]);
        let r = assign_rows(&Rows::default(), &b, &arena).expect("rows");
        let err = channel_bounds(&arena, &r, &b, 0.1, 101, 0.01).expect_err("pinched");
        match err {
            SoleError::PinchedChannel { channel, x_m, .. } => {
                assert_eq!(channel, 1);
                // Inflated block starts at 0.7; the conservative node sampling closes it one node
                // (0.05 m) early at the latest.
                assert!((0.65 - 1e-12..=0.7 + 1e-12).contains(&x_m), "{x_m}");
            }
            other => panic!("{other:?}"),
        }
    }
}
