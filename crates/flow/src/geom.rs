//! Positions and vectors.

use crate::field::{C64, Mag};

/// A point or vector in 3-D, metres (or metres per second for velocities), world frame, z up.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Point3 {
    /// x, metres, world frame.
    pub x: f64,
    /// y, metres, world frame.
    pub y: f64,
    /// z (altitude), metres, world frame.
    pub z: f64,
}

impl Point3 {
    /// A point from its coordinates.
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Point3 { x, y, z }
    }

    /// The horizontal part as `x + j y`.
    pub fn xy(self) -> C64 {
        C64::new(self.x, self.y)
    }

    /// A point from a horizontal `x + j y` and an altitude.
    pub fn from_xy(xy: C64, z: f64) -> Self {
        Point3 {
            x: xy.re,
            y: xy.im,
            z,
        }
    }

    /// All three coordinates finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
}

/// Smallest pairwise distance among `points` and the pair's indices, by a sort-and-sweep along
/// a slanted axis (expected `O(n log n)` for spread-out points; slanted so that grid
/// formations, whose columns share an `x`, do not degrade it). `None` with fewer than two.
pub fn closest_pair(points: &[C64]) -> Option<(f64, usize, usize)> {
    if points.len() < 2 {
        return None;
    }
    // Unit axis at 0.5 rad: the projection never exceeds the distance, so pruning is exact.
    let axis = C64::new(0.5f64.cos(), 0.5f64.sin());
    let key: Vec<f64> = points
        .iter()
        .map(|p| p.re * axis.re + p.im * axis.im)
        .collect();
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| key[a].total_cmp(&key[b]).then(a.cmp(&b)));
    let mut best = f64::INFINITY;
    let mut pair = (order[0], order[1]);
    for (k, &i) in order.iter().enumerate() {
        for &j in &order[k + 1..] {
            if key[j] - key[i] >= best {
                break;
            }
            let d = (points[j] - points[i]).mag();
            if d < best {
                best = d;
                pair = (i.min(j), i.max(j));
            }
        }
    }
    Some((best, pair.0, pair.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_pair_matches_brute_force() {
        let pts: Vec<C64> = (0..60)
            .map(|i| {
                let t = i as f64;
                C64::new((t * 1.7).sin() * 3.0, (t * 0.37).cos() * 2.0 + t * 0.01)
            })
            .collect();
        let mut brute = f64::INFINITY;
        for i in 0..pts.len() {
            for j in i + 1..pts.len() {
                brute = brute.min((pts[i] - pts[j]).mag());
            }
        }
        let (d, i, j) = closest_pair(&pts).unwrap();
        // A grid (shared columns and rows) too.
        let grid: Vec<C64> = (0..100)
            .map(|k| C64::new((k % 10) as f64 * 0.5, (k / 10) as f64 * 0.7))
            .collect();
        assert!((closest_pair(&grid).unwrap().0 - 0.5).abs() < 1e-12);
        assert_eq!(d, brute);
        assert_eq!((pts[i] - pts[j]).mag(), d);
        assert!(closest_pair(&pts[..1]).is_none());
    }
}
