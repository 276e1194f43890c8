//! Obstacle shapes, their inflation by the safety margin, and the geometry queries the channel
//! builder and the clearance check need.
//!
//! Inflation is exact: an obstacle inflated by `m` is the Minkowski sum of its footprint with a
//! disc of radius `m` (a circle grows to radius `r + m`; a convex polygon becomes a polygon with
//! rounded corners). It is never materialised; the queries below evaluate it in closed form:
//! the upper and lower envelopes `Y(X)` of the inflated shape (used for channel boundaries) and the
//! signed distance to the *uninflated* footprint (used to verify clearance).

use super::{Frame, Point, SoleError};

/// An obstacle footprint in the world frame (metres). Altitude is ignored: obstacles are vertical
/// prisms (the paper's cylinders with rectangle or diamond bases).
#[derive(Clone, Debug, PartialEq)]
pub enum Obstacle {
    /// A disc.
    Circle {
        /// Centre, metres, world frame.
        centre: Point,
        /// Radius, metres.
        radius_m: f64,
    },
    /// A rectangle with sides parallel to the world axes.
    Rectangle {
        /// Centre, metres, world frame.
        centre: Point,
        /// Half the extent along world x, metres.
        half_width_m: f64,
        /// Half the extent along world y, metres.
        half_height_m: f64,
    },
    /// A convex polygon; vertices in either winding order, no repeated closing vertex.
    ConvexPolygon {
        /// Vertices, metres, world frame.
        vertices: Vec<Point>,
    },
}

impl Obstacle {
    /// A diamond (rhombus) with diagonals along the world axes: vertices at `centre +- (half_width_m, 0)`
    /// and `centre +- (0, half_height_m)`.
    pub fn diamond(centre: Point, half_width_m: f64, half_height_m: f64) -> Self {
        Obstacle::ConvexPolygon {
            vertices: vec![
                Point::new(centre.x + half_width_m, centre.y),
                Point::new(centre.x, centre.y + half_height_m),
                Point::new(centre.x - half_width_m, centre.y),
                Point::new(centre.x, centre.y - half_height_m),
            ],
        }
    }

    /// Validates the footprint and expresses it in the channel frame.
    pub(crate) fn to_body(&self, index: usize, frame: &Frame) -> Result<Body, SoleError> {
        let bad = |reason: &'static str| SoleError::InvalidObstacle {
            obstacle: index,
            reason,
        };
        match self {
            Obstacle::Circle { centre, radius_m } => {
                if !centre.is_finite() || !radius_m.is_finite() {
                    return Err(bad("non-finite coordinate"));
                }
                if *radius_m <= 0.0 {
                    return Err(bad("radius must be positive"));
                }
                Ok(Body::Circle {
                    centre: frame.to_channel(*centre),
                    radius: *radius_m,
                })
            }
            Obstacle::Rectangle {
                centre,
                half_width_m,
                half_height_m,
            } => {
                if !centre.is_finite() || !half_width_m.is_finite() || !half_height_m.is_finite() {
                    return Err(bad("non-finite coordinate"));
                }
                if *half_width_m <= 0.0 || *half_height_m <= 0.0 {
                    return Err(bad("half extents must be positive"));
                }
                let (c, w, h) = (*centre, *half_width_m, *half_height_m);
                let world = [
                    Point::new(c.x - w, c.y - h),
                    Point::new(c.x + w, c.y - h),
                    Point::new(c.x + w, c.y + h),
                    Point::new(c.x - w, c.y + h),
                ];
                Ok(Body::Polygon {
                    vertices: world.iter().map(|p| frame.to_channel(*p)).collect(),
                })
            }
            Obstacle::ConvexPolygon { vertices } => {
                let mut v: Vec<Point> = vertices.iter().map(|p| frame.to_channel(*p)).collect();
                // The channel frame is a rigid motion: the rule holds in either frame.
                check_polygon(&v).map_err(bad)?;
                if signed_area(&v) < 0.0 {
                    v.reverse();
                }
                Ok(Body::Polygon { vertices: v })
            }
        }
    }
}

/// Whether `vertices` (metres, either winding, no repeated closing vertex) make a polygon the
/// SOLE planner accepts: 3 to [`MAX_POLYGON_VERTICES`] finite vertices enclosing a positive
/// area, convex. The reason otherwise. Scenario validation calls this too, so what validates
/// is what the planner builds.
pub fn check_polygon(vertices: &[Point]) -> Result<(), &'static str> {
    if vertices.len() < 3 {
        return Err("a polygon needs at least three vertices");
    }
    if vertices.len() > MAX_POLYGON_VERTICES {
        return Err("too many polygon vertices");
    }
    if vertices.iter().any(|p| !p.is_finite()) {
        return Err("non-finite coordinate");
    }
    let area = signed_area(vertices);
    if !(area.abs() > MIN_POLYGON_AREA) {
        return Err("polygon area is (nearly) zero");
    }
    let convex = if area < 0.0 {
        let ccw: Vec<Point> = vertices.iter().rev().copied().collect();
        is_convex_ccw(&ccw)
    } else {
        is_convex_ccw(vertices)
    };
    if convex {
        Ok(())
    } else {
        Err("polygon is not convex")
    }
}

/// Polygons with more vertices than this are rejected (they would only slow every query down).
pub const MAX_POLYGON_VERTICES: usize = 256;
/// Smallest accepted polygon area, square metres.
const MIN_POLYGON_AREA: f64 = 1e-12;

fn signed_area(v: &[Point]) -> f64 {
    let n = v.len();
    (0..n)
        .map(|i| {
            let (a, b) = (v[i], v[(i + 1) % n]);
            a.x * b.y - b.x * a.y
        })
        .sum::<f64>()
        * 0.5
}

/// True when a counter-clockwise polygon turns left (or goes straight) at every vertex and winds
/// exactly once (rejects self-intersecting stars).
fn is_convex_ccw(v: &[Point]) -> bool {
    let n = v.len();
    let mut turning = 0.0;
    for i in 0..n {
        let (a, b, c) = (v[i], v[(i + 1) % n], v[(i + 2) % n]);
        let (e1, e2) = (b.sub(a), c.sub(b));
        if e1.norm() == 0.0 || e2.norm() == 0.0 {
            return false;
        }
        let cross = e1.cross(e2);
        if cross < -1e-12 * e1.norm() * e2.norm() {
            return false;
        }
        turning += cross.atan2(e1.dot(e2));
    }
    (turning - std::f64::consts::TAU).abs() < 1e-6
}

/// An obstacle footprint in the channel frame, validated. Polygons are counter-clockwise.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Body {
    Circle { centre: Point, radius: f64 },
    Polygon { vertices: Vec<Point> },
}

impl Body {
    /// Centre of mass of the footprint, channel frame.
    pub(crate) fn centroid(&self) -> Point {
        match self {
            Body::Circle { centre, .. } => *centre,
            Body::Polygon { vertices } => {
                // Relative to the first vertex, so large offsets do not cost precision.
                let o = vertices[0];
                let n = vertices.len();
                let (mut a2, mut cx, mut cy) = (0.0, 0.0, 0.0);
                for i in 0..n {
                    let p = vertices[i].sub(o);
                    let q = vertices[(i + 1) % n].sub(o);
                    let w = p.cross(q);
                    a2 += w;
                    cx += (p.x + q.x) * w;
                    cy += (p.y + q.y) * w;
                }
                Point::new(o.x + cx / (3.0 * a2), o.y + cy / (3.0 * a2))
            }
        }
    }

    /// Signed distance from `p` to the uninflated footprint, metres: positive outside, negative
    /// inside.
    pub(crate) fn signed_distance(&self, p: Point) -> f64 {
        match self {
            Body::Circle { centre, radius } => p.sub(*centre).norm() - radius,
            Body::Polygon { vertices } => {
                let n = vertices.len();
                let mut inside = true;
                let mut best = f64::INFINITY;
                for i in 0..n {
                    let (a, b) = (vertices[i], vertices[(i + 1) % n]);
                    let e = b.sub(a);
                    let ap = p.sub(a);
                    if e.cross(ap) < 0.0 {
                        inside = false;
                    }
                    let t = (ap.dot(e) / e.dot(e)).clamp(0.0, 1.0);
                    let d = ap.sub(e.scale(t)).norm();
                    best = best.min(d);
                }
                if inside { -best } else { best }
            }
        }
    }

    /// The X interval covered by the footprint inflated by `m`, channel frame.
    pub(crate) fn support(&self, m: f64) -> (f64, f64) {
        match self {
            Body::Circle { centre, radius } => (centre.x - radius - m, centre.x + radius + m),
            Body::Polygon { vertices } => {
                let lo = vertices.iter().map(|v| v.x).fold(f64::INFINITY, f64::min);
                let hi = vertices
                    .iter()
                    .map(|v| v.x)
                    .fold(f64::NEG_INFINITY, f64::max);
                (lo - m, hi + m)
            }
        }
    }

    /// The upper (`side = 1`) or lower (`side = -1`) envelope of the footprint inflated by `m`
    /// at abscissa `x`: the largest (smallest) Y of the inflated shape on the vertical line `X = x`,
    /// or `None` if that line misses it.
    pub(crate) fn envelope(&self, x: f64, m: f64, side: f64) -> Option<f64> {
        match self {
            Body::Circle { centre, radius } => {
                let r = radius + m;
                let dx = x - centre.x;
                let h2 = r * r - dx * dx;
                (h2 >= 0.0).then(|| centre.y + side * h2.sqrt())
            }
            Body::Polygon { vertices } => {
                // The inflated polygon is the union of one capsule per edge (the polygon's own
                // interior lies below its upper edges' capsules), and a capsule's top is the higher
                // of its two end discs and its edge offset outward by `m`.
                let n = vertices.len();
                let mut best: Option<f64> = None;
                let mut take = |y: f64| {
                    let v = side * y;
                    best = Some(match best {
                        Some(b) if b >= v => b,
                        _ => v,
                    });
                };
                for i in 0..n {
                    let a = vertices[i];
                    let b = vertices[(i + 1) % n];
                    let dx = x - a.x;
                    let h2 = m * m - dx * dx;
                    if h2 >= 0.0 {
                        take(a.y + side * h2.sqrt());
                    }
                    let e = b.sub(a);
                    if e.x != 0.0 {
                        // Unit normal pointing towards `side`.
                        let len = e.norm();
                        let mut nx = -e.y / len;
                        let mut ny = e.x / len;
                        if ny * side < 0.0 {
                            nx = -nx;
                            ny = -ny;
                        }
                        let (ox, oy) = (a.x + m * nx, a.y + m * ny);
                        let (lo, hi) = if e.x > 0.0 {
                            (ox, ox + e.x)
                        } else {
                            (ox + e.x, ox)
                        };
                        if x >= lo && x <= hi {
                            take(oy + e.y * (x - ox) / e.x);
                        }
                    }
                }
                best.map(|b| side * b)
            }
        }
    }

    /// The abscissa where the upper (`side = 1`) or lower (`side = -1`) envelope is extreme.
    /// The envelope of a convex shape is concave (upper) or convex (lower), so its extreme over
    /// an interval is found by clamping this abscissa into the interval.
    pub(crate) fn extreme_x(&self, side: f64) -> f64 {
        match self {
            Body::Circle { centre, .. } => centre.x,
            Body::Polygon { vertices } => {
                let mut best = vertices[0];
                for v in vertices.iter().skip(1) {
                    if side * v.y > side * best.y {
                        best = *v;
                    }
                }
                best.x
            }
        }
    }

    /// The most extreme value (max for `side = 1`, min for `side = -1`) of the envelope over
    /// `[a, b]`, or `None` if the inflated shape does not reach into that interval.
    pub(crate) fn envelope_extreme_over(&self, a: f64, b: f64, m: f64, side: f64) -> Option<f64> {
        let (lo, hi) = self.support(m);
        let (a, b) = (a.max(lo), b.min(hi));
        if a > b {
            return None;
        }
        let x = self.extreme_x(side).clamp(a, b);
        // Support ends can miss the shape by rounding; fall back on the interval ends.
        self.envelope(x, m, side)
            .or_else(|| self.envelope(a, m, side))
            .or_else(|| self.envelope(b, m, side))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(o: &Obstacle) -> Body {
        o.to_body(0, &Frame::new(0.0)).expect("valid")
    }

    #[test]
    fn rectangle_envelope_has_rounded_corners() {
        let b = body(&Obstacle::Rectangle {
            centre: Point::new(0.0, 0.0),
            half_width_m: 0.2,
            half_height_m: 0.1,
        });
        let m = 0.05;
        let close = |v: Option<f64>, want: f64| v.is_some_and(|v| (v - want).abs() < 1e-12);
        assert!(close(b.envelope(0.0, m, 1.0), 0.15));
        assert!(close(b.envelope(0.0, m, -1.0), -0.15));
        // On the rounded corner: centre (0.2, 0.1), radius m.
        let y = b.envelope(0.23, m, 1.0).expect("inside support");
        assert!((y - (0.1 + (m * m - 0.03f64 * 0.03).sqrt())).abs() < 1e-12);
        assert_eq!(b.envelope(0.26, m, 1.0), None);
        let (lo, hi) = b.support(m);
        assert!((lo + 0.25).abs() < 1e-12 && (hi - 0.25).abs() < 1e-12);
    }

    #[test]
    fn diamond_envelope_is_the_offset_edge() {
        let b = body(&Obstacle::diamond(Point::new(1.0, 2.0), 0.3, 0.3));
        let m = 0.1;
        // Edge from (1.3, 2) to (1, 2.3) has outward normal (1, 1)/sqrt 2; at x = 1.1 the offset
        // line y = 2.3 - (x - 1) + m sqrt 2.
        let y = b.envelope(1.1, m, 1.0).expect("inside");
        assert!((y - (2.3 - 0.1 + m * 2f64.sqrt())).abs() < 1e-12, "{y}");
        // Peak: disc around the top vertex.
        assert!((b.envelope(1.0, m, 1.0).expect("inside") - 2.4).abs() < 1e-12);
        assert!((b.centroid().x - 1.0).abs() < 1e-12 && (b.centroid().y - 2.0).abs() < 1e-12);
    }

    #[test]
    fn envelope_matches_brute_force_distance() {
        // The envelope point must lie at distance m from the footprint, and slightly above it the
        // distance must exceed m.
        let b = body(&Obstacle::ConvexPolygon {
            vertices: vec![
                Point::new(0.0, 0.0),
                Point::new(1.0, -0.2),
                Point::new(1.3, 0.5),
                Point::new(0.4, 0.9),
            ],
        });
        let m = 0.12;
        for i in 0..=200 {
            let x = -0.2 + 1.7 * f64::from(i) / 200.0;
            for side in [1.0, -1.0] {
                if let Some(y) = b.envelope(x, m, side) {
                    let d = b.signed_distance(Point::new(x, y));
                    assert!((d - m).abs() < 1e-9, "x {x} side {side} d {d}");
                    let d2 = b.signed_distance(Point::new(x, y + side * 1e-6));
                    assert!(d2 > m, "x {x}");
                }
            }
        }
    }

    #[test]
    fn extreme_over_interval_is_the_max_of_the_envelope() {
        let b = body(&Obstacle::Circle {
            centre: Point::new(0.0, 0.0),
            radius_m: 0.5,
        });
        assert_eq!(b.envelope_extreme_over(-1.0, 1.0, 0.1, 1.0), Some(0.6));
        let y = b
            .envelope_extreme_over(0.2, 0.3, 0.1, 1.0)
            .expect("overlap");
        assert!((y - (0.36f64 - 0.04).sqrt()).abs() < 1e-12);
        assert_eq!(b.envelope_extreme_over(0.7, 0.8, 0.1, 1.0), None);
    }

    #[test]
    fn invalid_polygons_are_rejected() {
        let f = Frame::new(0.0);
        let star: Vec<Point> = (0..5)
            .map(|i| {
                let a = f64::from(i) * 4.0 * std::f64::consts::PI / 5.0;
                Point::new(a.cos(), a.sin())
            })
            .collect();
        assert!(matches!(
            Obstacle::ConvexPolygon { vertices: star }.to_body(3, &f),
            Err(SoleError::InvalidObstacle { obstacle: 3, .. })
        ));
        let concave = vec![
            Point::new(0.0, 0.0),
            Point::new(2.0, 0.0),
            Point::new(1.0, 0.3),
            Point::new(1.0, 2.0),
        ];
        assert!(
            Obstacle::ConvexPolygon { vertices: concave }
                .to_body(0, &f)
                .is_err()
        );
        // Clockwise input is accepted and reoriented.
        let cw = vec![
            Point::new(0.0, 0.0),
            Point::new(0.0, 1.0),
            Point::new(1.0, 1.0),
            Point::new(1.0, 0.0),
        ];
        let b = Obstacle::ConvexPolygon { vertices: cw }
            .to_body(0, &f)
            .expect("convex");
        assert!(b.signed_distance(Point::new(0.5, 0.5)) < 0.0);
        assert!((b.signed_distance(Point::new(2.0, 0.5)) - 1.0).abs() < 1e-12);
    }
}
