//! Tests of the SOLE map on the paper's arena and on small random arenas.

use super::*;
use crate::sole::{MeshOptions, Rows, Solver};
use proptest::prelude::*;
use std::sync::OnceLock;

/// The paper's arena `[-2.5, 2.5]^2` with eight obstacles in rows `Ybar = -1.15, -0.20, 1.10`.
/// Sizes are ours (the paper gives none), in metres:
/// - row 1 (`Ybar = -1.15`): rectangles 0.50 x 0.40 at x = -1.6 and 1.6, a diamond with
///   half-diagonals 0.30 x 0.30 at x = 0;
/// - row 2 (`Ybar = -0.20`): a diamond 0.30 x 0.35 (half-diagonals) at x = -0.8, a rectangle
///   0.50 x 0.50 at x = 0.8;
/// - row 3 (`Ybar = 1.10`): as row 1.
fn paper_obstacles() -> Vec<Obstacle> {
    let rect = |x: f64, y: f64, w: f64, h: f64| Obstacle::Rectangle {
        centre: Point::new(x, y),
        half_width_m: w,
        half_height_m: h,
    };
    vec![
        rect(-1.6, -1.15, 0.25, 0.2),
        Obstacle::diamond(Point::new(0.0, -1.15), 0.3, 0.3),
        rect(1.6, -1.15, 0.25, 0.2),
        Obstacle::diamond(Point::new(-0.8, -0.2), 0.3, 0.35),
        rect(0.8, -0.2, 0.25, 0.25),
        rect(-1.6, 1.1, 0.25, 0.2),
        Obstacle::diamond(Point::new(0.0, 1.1), 0.3, 0.3),
        rect(1.6, 1.1, 0.25, 0.2),
    ]
}

fn paper_arena() -> Arena {
    Arena::new(-2.5, 2.5, -2.5, 2.5)
}

/// Default options: `mu = eta = 0.05 m`, 201 x 41 nodes per channel, 1e-9 m, multigrid.
fn paper_map() -> &'static SoleMap {
    static MAP: OnceLock<SoleMap> = OnceLock::new();
    MAP.get_or_init(|| {
        SoleMap::build(&paper_arena(), &paper_obstacles(), &SoleOptions::default())
            .expect("the paper's arena meshes")
    })
}

/// Deterministic pseudo-random numbers in [0, 1) (a 64-bit LCG), so sampled tests repeat.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[test]
fn paper_arena_grid_is_unfolded_and_converged() {
    let map = paper_map();
    assert_eq!(map.channel_count(), 4);
    let rows = map.rows();
    assert_eq!(rows.len(), 3);
    for (r, want) in rows.iter().zip([-1.15, -0.20, 1.10]) {
        assert!((r - want).abs() < 1e-12, "{rows:?}");
    }
    let tol = MeshOptions::default().tolerance_m;
    for j in 0..4 {
        let rep = map.report(j).expect("channel");
        assert!(rep.max_update_m <= tol, "channel {j}: {rep:?}");
        assert!(
            rep.residual_m <= tol,
            "channel {j}: residual {}",
            rep.residual_m
        );
        assert!(rep.min_jacobian > 0.0);
        assert_eq!(rep.levels, 4);
        assert_eq!(rep.history.len(), rep.iterations);
        // The solve did real work: the first cycle moved nodes by much more than the tolerance.
        assert!(
            rep.history[0].max_update_m > 1e3 * tol,
            "{:?}",
            rep.history[0]
        );
        let g = map.grid(j).expect("grid");
        assert_eq!((g.nodes_phi, g.nodes_psi), (201, 41));
        // Independent re-check of every cell (not just the solver's own report).
        assert!(mesh::check_cells(j, g).is_ok());
    }
}

#[test]
fn boundary_grid_lines_keep_out_of_inflated_obstacles() {
    // The bottom and top rows of nodes are the conservative boundary polylines: every node is at
    // least mu + eta from every obstacle.
    let map = paper_map();
    let need = map.required_clearance_m();
    for j in 0..4 {
        let g = map.grid(j).expect("grid");
        for idx in 0..g.x.len() {
            let q = Point::new(g.x[idx], g.y[idx]);
            for b in &map.bodies {
                assert!(
                    b.signed_distance(q) >= need - 1e-12,
                    "channel {j} node {idx}"
                );
            }
        }
    }
}

#[test]
fn every_agent_path_clears_obstacles() {
    let map = paper_map();
    let need = map.required_clearance_m();
    // The paper's four agents start on the left, one per channel.
    let starts = [
        Point::new(-2.4, -1.8),
        Point::new(-2.4, -0.7),
        Point::new(-2.4, 0.45),
        Point::new(-2.4, 1.8),
    ];
    let agents = map.place_agents(&starts).expect("placed");
    for (a, q) in agents.iter().enumerate() {
        assert_eq!(q.channel, a);
        let c = map.line_clearance(q).expect("line");
        assert!(c.guaranteed_m >= need, "agent {a}: {c:?}");
        assert!(c.samples >= 200 * 8);
    }
    // And lines across each channel, from 0.5 % to 99.5 % of its psi range (the outermost hug
    // the conservative boundaries, which are mu + eta from the obstacles).
    let fractions = (1..=19)
        .map(|s| f64::from(s) / 20.0)
        .chain([0.005, 0.01, 0.99, 0.995]);
    for j in 0..4 {
        let (lo, hi) = map.psi_range(j).expect("channel");
        for s in fractions.clone() {
            let psi = lo + (hi - lo) * s;
            let q = PlanningPoint {
                channel: j,
                phi_m: -2.5,
                psi_m: psi,
            };
            let c = map.line_clearance(&q).expect("line");
            assert!(c.guaranteed_m >= need, "channel {j} psi {psi}: {c:?}");
            assert!(c.guaranteed_m <= c.sampled_m);
        }
    }
    // Fly Algorithm 5 to the end: 0.3 m/s at 100 Hz; each planned position clears every obstacle.
    let (dphi, dt) = (0.003, 0.01);
    let mut state = agents;
    let mut ticks = 0;
    loop {
        let moved = map.advance(&state, dphi, dt).expect("step");
        for m in &moved {
            let (d, _) = map.nearest_obstacle(map.frame.to_channel(m.position));
            assert!(d >= need, "tick {ticks}: {m:?}");
        }
        state = moved.iter().map(|m| m.planning).collect();
        ticks += 1;
        if moved.iter().all(|m| m.arrived) {
            for m in &moved {
                assert!((m.position.x - 2.5).abs() < 1e-9);
                assert_eq!(m.velocity_mps, Point::new(0.0, 0.0));
            }
            break;
        }
        assert!(ticks < 2000);
    }
    assert_eq!(ticks, (4.9f64 / dphi).ceil() as usize);
}

#[test]
fn explicit_rows_give_the_same_map() {
    let opts = SoleOptions {
        rows: Rows::Explicit {
            ordinates_m: vec![-1.15, -0.20, 1.10],
            tolerance_m: 1e-6,
        },
        mesh: MeshOptions {
            nodes_phi: 101,
            nodes_psi: 21,
            ..MeshOptions::default()
        },
        ..SoleOptions::default()
    };
    let auto = SoleOptions {
        rows: Rows::Auto { tolerance_m: 0.05 },
        ..opts.clone()
    };
    let a = SoleMap::build(&paper_arena(), &paper_obstacles(), &opts).expect("explicit");
    let b = SoleMap::build(&paper_arena(), &paper_obstacles(), &auto).expect("auto");
    for j in 0..4 {
        let (ga, gb) = (a.grid(j).expect("a"), b.grid(j).expect("b"));
        let diff =
            ga.y.iter()
                .zip(&gb.y)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
        assert!(diff < 1e-12, "channel {j}: {diff}");
    }
    assert_eq!(a.obstacle_row(4), Some(1));
}

#[test]
fn pinched_channel_is_an_error() {
    // Obstacle 4 (the rectangle at (0.8, -0.2)) made tall enough to reach past Ybar_1 = -1.15:
    // channel 1 closes where its inflated footprint starts, x = 0.8 - 0.25 - 0.1 = 0.45.
    let mut obs = paper_obstacles();
    obs[4] = Obstacle::Rectangle {
        centre: Point::new(0.8, -0.2),
        half_width_m: 0.25,
        half_height_m: 0.9,
    };
    let opts = SoleOptions {
        mesh: MeshOptions {
            nodes_phi: 101,
            nodes_psi: 21,
            ..MeshOptions::default()
        },
        ..SoleOptions::default()
    };
    match SoleMap::build(&paper_arena(), &obs, &opts) {
        Err(SoleError::PinchedChannel {
            channel,
            x_m,
            height_m,
        }) => {
            assert_eq!(channel, 1);
            // Conservative node sampling closes it at most one node (0.05 m) early.
            assert!(x_m > 0.45 - 0.05 - 1e-9 && x_m <= 0.45 + 1e-9, "{x_m}");
            assert!(height_m < opts.min_channel_height_m);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn inverse_of_forward_is_identity() {
    let map = paper_map();
    let mut rng = Lcg(7);
    let mut worst: f64 = 0.0;
    for _ in 0..2000 {
        let j = (rng.next() * 4.0) as usize;
        let (lo, hi) = map.psi_range(j).expect("channel");
        let q = PlanningPoint {
            channel: j,
            phi_m: -2.5 + 5.0 * rng.next(),
            // Keep off the shared boundary lines, which belong to the upper channel.
            psi_m: lo + (hi - lo) * (0.001 + 0.998 * rng.next()),
        };
        let f = map.forward(&q).expect("forward");
        let back = map.inverse(f.position).expect("inverse");
        assert_eq!(back.channel, j);
        worst = worst
            .max((back.phi_m - q.phi_m).abs())
            .max((back.psi_m - q.psi_m).abs());
        // And the other way round, in metres.
        let again = map.forward(&back).expect("forward");
        assert!(again.position.sub(f.position).norm() < 1e-12);
    }
    assert!(worst < 1e-9, "{worst}");
    // Nodes exactly, including the boundaries and corners.
    let g = map.grid(2).expect("grid");
    for &(i, k) in &[(0, 0), (200, 40), (100, 20), (0, 17), (57, 0)] {
        let p = Point::new(g.x[k * 201 + i], g.y[k * 201 + i]);
        let back = map.inverse(p).expect("node");
        let want_psi = g.psi_min_m + k as f64 * g.dpsi_m;
        let want_phi = g.phi_min_m + i as f64 * g.dphi_m;
        if k == 0 {
            // Shared with channel 1's top: belongs to channel 2 by Eq. nj.
            assert_eq!(back.channel, 2);
        }
        assert!((back.phi_m - want_phi).abs() < 1e-9 && (back.psi_m - want_psi).abs() < 1e-9);
    }
}

#[test]
fn points_outside_every_channel_have_no_inverse() {
    let map = paper_map();
    // Inside an obstacle, inside a safety margin, outside the arena.
    for p in [
        Point::new(0.0, -1.15),
        Point::new(0.0, -1.15 + 0.3 + 0.05),
        Point::new(2.6, 0.0),
        Point::new(0.0, f64::NAN),
    ] {
        assert_eq!(map.inverse(p), None, "{p:?}");
    }
}

#[test]
fn forward_map_is_c1_across_cells() {
    let map = paper_map();
    let mut worst_value: f64 = 0.0;
    let mut worst_slope: f64 = 0.0;
    for j in 0..4 {
        for &(i, k) in &[(10, 5), (57, 19), (120, 33), (199, 38)] {
            for t in [0.0, 0.3, 0.71, 1.0] {
                // Across the vertical edge between cells i and i+1 and the horizontal edge between
                // cells k and k+1: values and both partial derivatives agree.
                let l = map.eval_cell(j, i, k, 1.0, t);
                let r = map.eval_cell(j, i + 1, k, 0.0, t);
                let b = map.eval_cell(j, i, k, t, 1.0);
                let a = map.eval_cell(j, i, k + 1, t, 0.0);
                for (x, y) in [(l, r), (b, a)] {
                    worst_value = worst_value.max(x.0.sub(y.0).norm());
                    worst_slope = worst_slope
                        .max(x.1.sub(y.1).norm())
                        .max(x.2.sub(y.2).norm());
                }
            }
        }
        // Numerically through the public map: one-sided difference quotients of the position on
        // either side of a cell edge agree with each other and with the analytic derivative.
        let g = map.grid(j).expect("grid");
        let h = 1e-6;
        for i in [20, 80, 150] {
            let phi_edge = g.phi_min_m + i as f64 * g.dphi_m;
            let psi = g.psi_min_m + 13.37 * g.dpsi_m;
            let at = |phi: f64| {
                map.forward(&PlanningPoint {
                    channel: j,
                    phi_m: phi,
                    psi_m: psi,
                })
                .expect("forward")
            };
            let c = at(phi_edge);
            let left = c.position.sub(at(phi_edge - h).position).scale(1.0 / h);
            let right = at(phi_edge + h).position.sub(c.position).scale(1.0 / h);
            let scale = c.d_dphi.norm();
            assert!(
                left.sub(right).norm() < 1e-4 * scale.max(1.0),
                "{left:?} {right:?}"
            );
            assert!(left.sub(c.d_dphi).norm() < 1e-4 * scale.max(1.0));
        }
    }
    assert!(worst_value < 1e-12, "{worst_value}");
    assert!(worst_slope < 1e-12, "{worst_slope}");
}

#[test]
fn velocity_is_the_derivative_of_the_planned_path() {
    let map = paper_map();
    let q = map.place_agents(&[Point::new(-1.0, 0.4)]).expect("placed");
    let (dphi, dt) = (0.003, 0.01);
    let a = map.advance(&q, dphi, dt).expect("step");
    let b = map.advance(&[a[0].planning], dphi, dt).expect("step");
    let c = map.advance(&[b[0].planning], dphi, dt).expect("step");
    // Central difference of positions over two ticks vs the feed-forward at the middle tick.
    let fd = c[0].position.sub(a[0].position).scale(1.0 / (2.0 * dt));
    let v = b[0].velocity_mps;
    assert!(fd.sub(v).norm() < 1e-3 * v.norm(), "{fd:?} {v:?}");
    assert_eq!(b[0].planning.psi_m, q[0].psi_m);
    // The stateless tick agrees with the stateful one.
    let s = map.step(&[a[0].position], dphi, dt).expect("step");
    assert!(s[0].position.sub(b[0].position).norm() < 1e-9);
}

#[test]
fn bad_agent_starts_are_named() {
    let map = paper_map();
    let starts = [Point::new(-2.4, 0.0), Point::new(1.6, 1.1)];
    assert_eq!(
        map.place_agents(&starts),
        Err(SoleError::AgentInObstacle {
            agent: 1,
            obstacle: 7
        })
    );
    let outside = [Point::new(3.0, 0.0)];
    assert!(matches!(
        map.place_agents(&outside),
        Err(SoleError::AgentOutsideChannels { agent: 0, .. })
    ));
    // In the safety margin of obstacle 7 but not inside it.
    let margin = [
        Point::new(-2.0, 0.0),
        Point::new(-2.4, 0.3),
        Point::new(1.6, 1.34),
    ];
    assert!(matches!(
        map.place_agents(&margin),
        Err(SoleError::AgentOutsideChannels { agent: 2, .. })
    ));
    assert!(matches!(
        map.step(&margin, 0.01, 0.01),
        Err(SoleError::AgentOutsideChannels { agent: 2, .. })
    ));
}

#[test]
fn line_hugging_an_obstacle_is_rejected() {
    // With the clearance requirement above what the channel geometry was built for, an agent
    // line along the detour fails the verification and names the agent.
    let map = paper_map();
    let (lo, _) = map.psi_range(1).expect("channel");
    let q = PlanningPoint {
        channel: 1,
        phi_m: -2.5,
        psi_m: lo + 1e-3,
    };
    let c = map.line_clearance(&q).expect("line");
    assert!(c.guaranteed_m < map.required_clearance_m() + 0.01, "{c:?}");
    let mut strict = map.clone();
    strict.required_m += 0.05;
    let start = map.forward(&q).expect("forward").position;
    match strict.place_agents(&[Point::new(-2.4, 0.0), start]) {
        Err(SoleError::InsufficientClearance {
            agent, required_m, ..
        }) => {
            assert_eq!(agent, 1);
            assert!((required_m - 0.15).abs() < 1e-12);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn rotated_frame_rotates_the_map() {
    // The same scene turned by 90 degrees and flown with theta = 90 degrees gives the same grid in
    // the channel frame and world positions turned by 90 degrees.
    let small = MeshOptions {
        nodes_phi: 65,
        nodes_psi: 17,
        ..MeshOptions::default()
    };
    let base = SoleOptions {
        mesh: small,
        ..SoleOptions::default()
    };
    let turn = |p: Point| Point::new(-p.y, p.x);
    let turned: Vec<Obstacle> = paper_obstacles()
        .iter()
        .map(|o| match o {
            Obstacle::Rectangle {
                centre,
                half_width_m,
                half_height_m,
            } => Obstacle::Rectangle {
                centre: turn(*centre),
                half_width_m: *half_height_m,
                half_height_m: *half_width_m,
            },
            Obstacle::ConvexPolygon { vertices } => Obstacle::ConvexPolygon {
                vertices: vertices.iter().map(|v| turn(*v)).collect(),
            },
            Obstacle::Circle { centre, radius_m } => Obstacle::Circle {
                centre: turn(*centre),
                radius_m: *radius_m,
            },
        })
        .collect();
    let a = SoleMap::build(&paper_arena(), &paper_obstacles(), &base).expect("theta 0");
    let b = SoleMap::build(
        &paper_arena(),
        &turned,
        &SoleOptions {
            theta_rad: std::f64::consts::FRAC_PI_2,
            ..base
        },
    )
    .expect("theta 90");
    let q = PlanningPoint {
        channel: 2,
        phi_m: 0.3,
        psi_m: 0.5,
    };
    let (fa, fb) = (a.forward(&q).expect("a"), b.forward(&q).expect("b"));
    assert!(turn(fa.position).sub(fb.position).norm() < 1e-9);
    assert!(turn(fa.d_dphi).sub(fb.d_dphi).norm() < 1e-9);
    let back = b.inverse(fb.position).expect("inverse");
    assert!((back.phi_m - 0.3).abs() < 1e-9 && (back.psi_m - 0.5).abs() < 1e-9);
}

#[test]
fn builds_are_bit_identical() {
    let opts = SoleOptions {
        mesh: MeshOptions {
            nodes_phi: 101,
            nodes_psi: 21,
            ..MeshOptions::default()
        },
        ..SoleOptions::default()
    };
    let run = || {
        let map = SoleMap::build(&paper_arena(), &paper_obstacles(), &opts).expect("builds");
        let agents = map
            .place_agents(&[Point::new(-2.4, -0.7), Point::new(-2.4, 0.45)])
            .expect("placed");
        let mut bits: Vec<u64> = Vec::new();
        for j in 0..map.channel_count() {
            let g = map.grid(j).expect("grid");
            bits.extend(g.x.iter().chain(&g.y).map(|v| v.to_bits()));
            let r = map.report(j).expect("report");
            bits.extend(
                r.history
                    .iter()
                    .flat_map(|h| [h.max_update_m.to_bits(), h.residual_m.to_bits()]),
            );
        }
        let mut state = agents;
        for _ in 0..300 {
            let m = map.advance(&state, 0.01, 0.01).expect("step");
            bits.extend(m.iter().flat_map(|a| {
                [
                    a.position.x.to_bits(),
                    a.position.y.to_bits(),
                    a.velocity_mps.x.to_bits(),
                    a.velocity_mps.y.to_bits(),
                ]
            }));
            state = m.iter().map(|a| a.planning).collect();
        }
        bits
    };
    let (a, b) = (run(), run());
    assert!(a.len() > 10_000);
    assert!(a == b);
}

#[test]
fn sor_reaches_the_same_grid_on_a_small_arena() {
    let mg = SoleOptions {
        mesh: MeshOptions {
            nodes_phi: 41,
            nodes_psi: 9,
            ..MeshOptions::default()
        },
        ..SoleOptions::default()
    };
    let sor = SoleOptions {
        mesh: MeshOptions {
            solver: Solver::Sor { omega: 1.6 },
            max_iterations: 20_000,
            ..mg.mesh
        },
        ..mg.clone()
    };
    let a = SoleMap::build(&paper_arena(), &paper_obstacles(), &mg).expect("mg");
    let b = SoleMap::build(&paper_arena(), &paper_obstacles(), &sor).expect("sor");
    for j in 0..4 {
        let (ga, gb) = (a.grid(j).expect("a"), b.grid(j).expect("b"));
        let diff =
            ga.x.iter()
                .zip(&gb.x)
                .chain(ga.y.iter().zip(&gb.y))
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
        assert!(diff < 1e-7, "channel {j}: {diff}");
    }
}

fn arb_obstacle() -> impl Strategy<Value = Obstacle> {
    let centre = (-3.0..3.0f64, -3.0..3.0f64).prop_map(|(x, y)| Point::new(x, y));
    prop_oneof![
        (centre.clone(), -0.1..1.0f64).prop_map(|(c, r)| Obstacle::Circle {
            centre: c,
            radius_m: r
        }),
        (centre.clone(), -0.1..1.0f64, 0.0..1.0f64).prop_map(|(c, w, h)| Obstacle::Rectangle {
            centre: c,
            half_width_m: w,
            half_height_m: h
        }),
        (centre.clone(), 0.0..1.0f64, 0.0..1.0f64).prop_map(|(c, w, h)| Obstacle::diamond(c, w, h)),
        prop::collection::vec((-3.0..3.0f64, -3.0..3.0f64), 0..7).prop_map(|v| {
            Obstacle::ConvexPolygon {
                vertices: v.into_iter().map(|(x, y)| Point::new(x, y)).collect(),
            }
        }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Random scenes either build or give a typed error; agents anywhere either move or give a
    /// typed error. Nothing panics.
    #[test]
    fn random_scenes_build_or_fail_cleanly(
        obstacles in prop::collection::vec(arb_obstacle(), 0..6),
        theta in -3.2..3.2f64,
        auto_rows in any::<bool>(),
        agents in prop::collection::vec((-3.0..3.0f64, -3.0..3.0f64), 1..4),
    ) {
        let opts = SoleOptions {
            theta_rad: theta,
            rows: if auto_rows {
                Rows::Auto { tolerance_m: 0.1 }
            } else {
                Rows::Explicit { ordinates_m: vec![-1.0, 0.5], tolerance_m: 0.4 }
            },
            mesh: MeshOptions {
                nodes_phi: 33,
                nodes_psi: 9,
                max_iterations: 60,
                ..MeshOptions::default()
            },
            ..SoleOptions::default()
        };
        let agents: Vec<Point> = agents.into_iter().map(|(x, y)| Point::new(x, y)).collect();
        if let Ok(map) = SoleMap::build(&paper_arena(), &obstacles, &opts) {
            for j in 0..map.channel_count() {
                let g = map.grid(j).expect("grid");
                prop_assert!(mesh::check_cells(j, g).is_ok());
            }
            // Round trip at a few interior planning points of every channel.
            for j in 0..map.channel_count() {
                let (lo, hi) = map.psi_range(j).expect("channel");
                for (a, b) in [(0.13, 0.5), (0.5, 0.21), (0.77, 0.9)] {
                    let q = PlanningPoint { channel: j, phi_m: -2.5 + 5.0 * a, psi_m: lo + (hi - lo) * b };
                    let f = map.forward(&q).expect("forward inside S_j");
                    let back = map.inverse(f.position);
                    prop_assert!(back.is_some(), "{:?}", q);
                    let back = back.expect("checked");
                    let again = map.forward(&back).expect("forward");
                    prop_assert!(again.position.sub(f.position).norm() < 1e-9);
                    prop_assert!(back.channel == j && (back.phi_m - q.phi_m).abs() < 1e-9
                        && (back.psi_m - q.psi_m).abs() < 1e-9, "{:?} {:?}", q, back);
                }
            }
            if let Ok(q) = map.place_agents(&agents) {
                let m = map.step(&agents, 0.05, 0.1);
                let typed = m.is_ok() || matches!(m, Err(SoleError::InsufficientClearance { .. }));
                prop_assert!(typed, "{:?}", m);
                for (a, p) in q.iter().zip(&agents) {
                    let f = map.forward(a).expect("placed agents map forward");
                    prop_assert!(f.position.sub(*p).norm() < 1e-8);
                }
            }
        }
    }
}

#[test]
fn speed_bound_bounds_the_line_speed() {
    // The clearance guarantee rests on this bound: it must dominate |dP/dphi| everywhere along
    // the line, including the steep cells beside the rectangles.
    let map = paper_map();
    let mut tightest: f64 = 0.0;
    for j in 0..4 {
        let cm = &map.channels[j];
        for k in [0, 1, 20, 38, 39] {
            for v in [0.0, 0.37, 1.0] {
                for i in 0..cm.cells_phi() {
                    let bound = cm.speed_bound(i, k, v);
                    for s in 0..=20 {
                        let (_, pu, _) = cm.eval(i, k, f64::from(s) / 20.0, v);
                        let speed = pu.norm() / cm.grid.dphi_m;
                        assert!(speed <= bound * (1.0 + 1e-12), "ch {j} cell ({i}, {k})");
                        tightest = tightest.max(speed / bound);
                    }
                }
            }
        }
    }
    // Not vacuous: somewhere the bound is nearly attained.
    assert!(tightest > 0.99, "{tightest}");
}

#[test]
fn bicubic_map_is_unfolded_between_the_checked_points() {
    // The build checks the bicubic Jacobian at nodes and cell centres; on the paper's arena it
    // is positive on a 6 x 6 sample of every cell too.
    let map = paper_map();
    let mut min_jac = f64::INFINITY;
    for j in 0..4 {
        let cm = &map.channels[j];
        for k in 0..cm.cells_psi() {
            for i in 0..cm.cells_phi() {
                for a in 0..6 {
                    for b in 0..6 {
                        let (u, v) = (f64::from(a) / 5.0, f64::from(b) / 5.0);
                        let (_, pu, pv) = cm.eval(i, k, u, v);
                        let jac = pu.cross(pv) / (cm.grid.dphi_m * cm.grid.dpsi_m);
                        assert!(
                            jac > 0.0,
                            "channel {j} cell ({i}, {k}) at ({u}, {v}): {jac}"
                        );
                        min_jac = min_jac.min(jac);
                    }
                }
            }
        }
    }
    assert!(min_jac > 0.0 && min_jac < 1.0, "{min_jac}");
}

#[test]
fn starts_on_a_row_line_are_refused_and_just_inside_accepted() {
    let map = paper_map();
    assert!(matches!(
        map.place_agents(&[Point::new(-2.4, -0.2)]),
        Err(SoleError::InsufficientClearance { agent: 0, .. })
    ));
    for y in [-0.2001, -0.1999] {
        let q = map
            .place_agents(&[Point::new(-2.4, y)])
            .expect("inside a channel");
        let c = map.line_clearance(&q[0]).expect("line");
        assert!(c.guaranteed_m >= map.required_clearance_m() && c.guaranteed_m < 0.1005);
    }
}

#[test]
fn folded_grid_is_an_error_not_a_map() {
    // A 5 cm slit under a tall block, meshed with only 5 x 3 nodes: the grid cannot follow the
    // boundary without folding, and the build says where instead of returning the grid.
    let obs = [Obstacle::Rectangle {
        centre: Point::new(0.03, 0.0),
        half_width_m: 0.1,
        half_height_m: 0.85,
    }];
    let opts = SoleOptions {
        mesh: MeshOptions {
            nodes_phi: 5,
            nodes_psi: 3,
            max_iterations: 2000,
            ..MeshOptions::default()
        },
        min_channel_height_m: 0.001,
        ..SoleOptions::default()
    };
    match SoleMap::build(&Arena::new(-1.0, 1.0, -1.0, 1.0), &obs, &opts) {
        Err(SoleError::FoldedCell {
            channel,
            i,
            k,
            jacobian,
        }) => {
            assert_eq!(channel, 0);
            assert!(i < 4 && k < 2 && jacobian <= 0.0);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn deep_step_meshes_through_the_fallback() {
    // A block filling 80 % of both channels' height: its faces rise 0.8 m over one node
    // spacing. Plain multigrid stalls there; the safer restart converges, and the grid is
    // unfolded and within tolerance.
    let obs = [Obstacle::Rectangle {
        centre: Point::new(0.03, 0.0),
        half_width_m: 0.1,
        half_height_m: 0.7,
    }];
    let map = SoleMap::build(
        &Arena::new(-1.0, 1.0, -1.0, 1.0),
        &obs,
        &SoleOptions::default(),
    )
    .expect("meshes");
    let tol = MeshOptions::default().tolerance_m;
    for j in 0..2 {
        let r = map.report(j).expect("report");
        assert_eq!(r.attempts, 2, "channel {j}");
        assert!(r.max_update_m <= tol && r.residual_m <= tol && r.min_jacobian > 0.0);
        assert!(r.work_units > r.iterations as f64);
    }
    let q = map.place_agents(&[Point::new(-0.9, -0.5)]).expect("placed");
    assert!(map.line_clearance(&q[0]).expect("line").guaranteed_m >= map.required_clearance_m());
}

#[test]
fn mid_channel_paths_keep_a_moderate_speed_factor() {
    // |d(x, y)/dphi| is the physical speed per unit phi rate: near 1 mid-channel, larger on lines
    // hugging a rectangle's face (there the boundary rises over one node spacing).
    let map = paper_map();
    let agents = map
        .place_agents(&[
            Point::new(-2.4, -1.8),
            Point::new(-2.4, -0.7),
            Point::new(-2.4, 0.45),
            Point::new(-2.4, 1.8),
        ])
        .expect("placed");
    let factor = |q: &PlanningPoint| {
        (0..=2000)
            .map(|t| {
                let phi = -2.5 + 5.0 * f64::from(t) / 2000.0;
                map.forward(&PlanningPoint { phi_m: phi, ..*q })
                    .expect("forward")
                    .d_dphi
                    .norm()
            })
            .fold(0.0, f64::max)
    };
    for q in &agents {
        let f = factor(q);
        assert!((1.0..1.5).contains(&f), "{q:?}: {f}");
    }
    let (lo, hi) = map.psi_range(1).expect("channel");
    let hugging = PlanningPoint {
        channel: 1,
        phi_m: -2.5,
        psi_m: lo + 0.02 * (hi - lo),
    };
    assert!(factor(&hugging) > 4.0);
}
