//! Plane geometry for obstacles, arenas and start/goal checks (metres, world frame).

/// A point or vector in the horizontal plane, metres, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vec2 {
    /// x, metres, world frame.
    pub x: f64,
    /// y, metres, world frame.
    pub y: f64,
}

impl Vec2 {
    /// A point from its coordinates, metres.
    pub const fn new(x: f64, y: f64) -> Vec2 {
        Vec2 { x, y }
    }

    /// Euclidean distance to `o`, metres.
    pub fn distance(self, o: Vec2) -> f64 {
        (self.x - o.x).hypot(self.y - o.y)
    }
}

impl From<[f64; 2]> for Vec2 {
    fn from(a: [f64; 2]) -> Vec2 {
        Vec2::new(a[0], a[1])
    }
}

/// An axis-aligned box, metres, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3 {
    /// Lower corner `[x, y, z]`, metres, world frame.
    pub min_m: [f64; 3],
    /// Upper corner `[x, y, z]`, metres, world frame (each strictly above `min_m`).
    pub max_m: [f64; 3],
}

impl Box3 {
    /// Whether the horizontal point lies inside or on the box's footprint.
    pub fn contains_xy(&self, p: Vec2) -> bool {
        self.min_m[0] <= p.x && p.x <= self.max_m[0] && self.min_m[1] <= p.y && p.y <= self.max_m[1]
    }

    /// Whether `other` lies inside or on this box.
    pub fn contains_box(&self, other: &Box3) -> bool {
        (0..3).all(|i| self.min_m[i] <= other.min_m[i] && other.max_m[i] <= self.max_m[i])
    }
}

/// A SOLE obstacle footprint (a vertical cylinder over it), metres, world frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Obstacle {
    /// Axis-aligned rectangle.
    Rectangle {
        /// Centre, metres, world frame.
        center: Vec2,
        /// Extent along x, metres.
        width_m: f64,
        /// Extent along y, metres.
        height_m: f64,
    },
    /// Rhombus with axis-aligned diagonals of the given lengths.
    Diamond {
        /// Centre, metres, world frame.
        center: Vec2,
        /// Diagonal along x, metres.
        width_m: f64,
        /// Diagonal along y, metres.
        height_m: f64,
    },
    /// Circle.
    Circle {
        /// Centre, metres, world frame.
        center: Vec2,
        /// Radius, metres.
        radius_m: f64,
    },
    /// Simple polygon, vertices in order (either orientation).
    Polygon {
        /// Vertices, metres, world frame.
        vertices: Vec<Vec2>,
    },
}

impl Obstacle {
    /// Polygon outline (a circle has none; use [`Obstacle::distance`] and
    /// [`Obstacle::y_range_at`], which treat it exactly).
    pub fn outline(&self) -> Vec<Vec2> {
        match self {
            Obstacle::Rectangle {
                center: c,
                width_m: w,
                height_m: h,
            } => vec![
                Vec2::new(c.x - w / 2.0, c.y - h / 2.0),
                Vec2::new(c.x + w / 2.0, c.y - h / 2.0),
                Vec2::new(c.x + w / 2.0, c.y + h / 2.0),
                Vec2::new(c.x - w / 2.0, c.y + h / 2.0),
            ],
            Obstacle::Diamond {
                center: c,
                width_m: w,
                height_m: h,
            } => vec![
                Vec2::new(c.x, c.y - h / 2.0),
                Vec2::new(c.x + w / 2.0, c.y),
                Vec2::new(c.x, c.y + h / 2.0),
                Vec2::new(c.x - w / 2.0, c.y),
            ],
            Obstacle::Circle { .. } => Vec::new(),
            Obstacle::Polygon { vertices } => vertices.clone(),
        }
    }

    /// Bounding box `(min, max)` of the footprint.
    pub fn bounds(&self) -> (Vec2, Vec2) {
        if let Obstacle::Circle {
            center: c,
            radius_m: r,
        } = self
        {
            return (Vec2::new(c.x - r, c.y - r), Vec2::new(c.x + r, c.y + r));
        }
        let pts = self.outline();
        let mut lo = Vec2::new(f64::INFINITY, f64::INFINITY);
        let mut hi = Vec2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
        for p in pts {
            lo = Vec2::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = Vec2::new(hi.x.max(p.x), hi.y.max(p.y));
        }
        (lo, hi)
    }

    /// Distance from `p` to the footprint, metres; zero inside.
    pub fn distance(&self, p: Vec2) -> f64 {
        if let Obstacle::Circle { center, radius_m } = self {
            return (p.distance(*center) - radius_m).max(0.0);
        }
        let pts = self.outline();
        if point_in_polygon(p, &pts) {
            return 0.0;
        }
        edges(&pts)
            .map(|(a, b)| segment_distance(p, a, b))
            .fold(f64::INFINITY, f64::min)
    }

    /// The footprint's lowest and highest y on the vertical line at `x`, if it meets it.
    pub fn y_range_at(&self, x: f64) -> Option<(f64, f64)> {
        if let Obstacle::Circle {
            center: c,
            radius_m: r,
        } = self
        {
            let dx = x - c.x;
            let h2 = r * r - dx * dx;
            return (h2 >= 0.0).then(|| (c.y - h2.sqrt(), c.y + h2.sqrt()));
        }
        let pts = self.outline();
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for (a, b) in edges(&pts) {
            let (x0, x1) = (a.x.min(b.x), a.x.max(b.x));
            if x < x0 || x > x1 {
                continue;
            }
            if (b.x - a.x).abs() < 1e-12 {
                lo = lo.min(a.y.min(b.y));
                hi = hi.max(a.y.max(b.y));
            } else {
                let y = a.y + (b.y - a.y) * (x - a.x) / (b.x - a.x);
                lo = lo.min(y);
                hi = hi.max(y);
            }
        }
        (lo <= hi).then_some((lo, hi))
    }

    /// Area centroid of the footprint.
    pub fn centroid(&self) -> Vec2 {
        match self {
            Obstacle::Rectangle { center, .. }
            | Obstacle::Diamond { center, .. }
            | Obstacle::Circle { center, .. } => *center,
            Obstacle::Polygon { vertices } => polygon_centroid(vertices),
        }
    }
}

/// Twice the signed area of a polygon (positive counter-clockwise), square metres.
pub fn signed_area2(pts: &[Vec2]) -> f64 {
    edges(pts).map(|(a, b)| a.x * b.y - b.x * a.y).sum()
}

fn polygon_centroid(pts: &[Vec2]) -> Vec2 {
    let a2 = signed_area2(pts);
    if a2.abs() < 1e-12 {
        let n = pts.len().max(1) as f64;
        let s = pts
            .iter()
            .fold(Vec2::new(0.0, 0.0), |s, p| Vec2::new(s.x + p.x, s.y + p.y));
        return Vec2::new(s.x / n, s.y / n);
    }
    let (mut cx, mut cy) = (0.0, 0.0);
    for (a, b) in edges(pts) {
        let c = a.x * b.y - b.x * a.y;
        cx += (a.x + b.x) * c;
        cy += (a.y + b.y) * c;
    }
    Vec2::new(cx / (3.0 * a2), cy / (3.0 * a2))
}

/// Consecutive vertex pairs, closing the polygon.
pub fn edges(pts: &[Vec2]) -> impl Iterator<Item = (Vec2, Vec2)> + '_ {
    let n = pts.len();
    (0..n).filter_map(move |i| Some((*pts.get(i)?, *pts.get((i + 1) % n)?)))
}

/// Even-odd point-in-polygon test; points on the boundary may go either way.
pub fn point_in_polygon(p: Vec2, pts: &[Vec2]) -> bool {
    let mut inside = false;
    for (a, b) in edges(pts) {
        if (a.y > p.y) != (b.y > p.y) {
            let x = a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y);
            if p.x < x {
                inside = !inside;
            }
        }
    }
    inside
}

/// Distance from `p` to the segment `a`-`b`, metres.
pub fn segment_distance(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p.x - a.x) * dx + (p.y - a.y) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    p.distance(Vec2::new(a.x + t * dx, a.y + t * dy))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diamond_extent_narrows_towards_its_tips() {
        let d = Obstacle::Diamond {
            center: Vec2::new(0.0, 1.0),
            width_m: 2.0,
            height_m: 1.0,
        };
        let (lo, hi) = d.y_range_at(0.5).unwrap_or((0.0, 0.0));
        assert!(
            (lo - 0.75).abs() < 1e-12 && (hi - 1.25).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert_eq!(d.y_range_at(1.5), None);
        assert!((d.distance(Vec2::new(0.0, 2.0)) - 0.5).abs() < 1e-12);
        assert_eq!(d.distance(Vec2::new(0.0, 1.0)), 0.0);
    }

    #[test]
    fn circle_and_polygon_queries() {
        let c = Obstacle::Circle {
            center: Vec2::new(1.0, 0.0),
            radius_m: 0.5,
        };
        assert_eq!(c.y_range_at(1.0), Some((-0.5, 0.5)));
        assert!((c.distance(Vec2::new(2.0, 0.0)) - 0.5).abs() < 1e-12);
        let tri = Obstacle::Polygon {
            vertices: vec![
                Vec2::new(0.0, 0.0),
                Vec2::new(3.0, 0.0),
                Vec2::new(0.0, 3.0),
            ],
        };
        let g = tri.centroid();
        assert!((g.x - 1.0).abs() < 1e-12 && (g.y - 1.0).abs() < 1e-12);
        assert!(point_in_polygon(Vec2::new(0.5, 0.5), &tri.outline()));
        assert!(!point_in_polygon(Vec2::new(2.0, 2.0), &tri.outline()));
    }
}
