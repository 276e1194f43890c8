//! What the flow benches share: the formation of `compare.rs` (a 0.35 m lattice flying +x
//! past M failed agents on a 2 m grid, exclusion radius 0.4 m, lattice points within 0.55 m of
//! a failed agent left empty, goals 50 m downstream).

use streamline_flow::{AgentId, Point3, SingularAgent, TeamAgent};

pub const PITCH: f64 = 0.35;
pub const FAILED_SPACING: f64 = 2.0;
pub const DELTA: f64 = 0.4;
pub const CLEAR: f64 = 0.55;

/// `n` agents of the lattice and the `m` failed agents.
pub fn scenario(n: usize, m: usize) -> (Vec<TeamAgent>, Vec<SingularAgent>) {
    let side = (m as f64).sqrt().ceil() as usize;
    let singular: Vec<SingularAgent> = (0..m)
        .map(|k| SingularAgent {
            id: AgentId(100_000 + k as u32),
            position: Point3::new(
                FAILED_SPACING * (k % side) as f64,
                FAILED_SPACING * (k / side) as f64,
                1.0,
            ),
            radius: DELTA,
            velocity: Point3::new(0.0, 0.0, 0.0),
        })
        .collect();
    let centre = FAILED_SPACING * (side as f64 - 1.0) / 2.0;
    let cols = (n as f64).sqrt().ceil() as usize;
    let width = PITCH * (cols as f64 - 1.0);
    let mut agents = Vec::with_capacity(n);
    // Rows are added until n lattice points are clear of every zone.
    'fill: for r in 0.. {
        for c in 0..cols {
            let p = Point3::new(
                c as f64 * PITCH - width / 2.0,
                centre - width / 2.0 + r as f64 * PITCH,
                1.0,
            );
            let clear = singular
                .iter()
                .all(|s| (p.xy() - s.position.xy()).norm() > CLEAR);
            if clear {
                agents.push(TeamAgent {
                    id: AgentId(agents.len() as u32),
                    position: p,
                    goal: Point3::new(p.x + 50.0, p.y, p.z),
                });
                if agents.len() == n {
                    break 'fill;
                }
            }
        }
    }
    (agents, singular)
}
