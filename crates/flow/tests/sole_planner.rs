//! The SOLE planner (Algorithm 5) on the paper's arena, flown over virtual time with perfect
//! tracking (each tick reports the previous tick's planned positions).
//!
//! Arena `[-2.5, 2.5]^2` with eight obstacles in rows `Ybar = -1.15, -0.20, 1.10`, the sizes of
//! the map's own tests (`src/sole/map/tests.rs`; the paper gives none), in metres:
//! - row 1 (`Ybar = -1.15`): rectangles 0.50 x 0.40 at x = -1.6 and 1.6, a diamond with
//!   half-diagonals 0.30 x 0.30 at x = 0;
//! - row 2 (`Ybar = -0.20`): a diamond with half-diagonals 0.30 x 0.35 at x = -0.8, a rectangle
//!   0.50 x 0.50 at x = 0.8;
//! - row 3 (`Ybar = 1.10`): as row 1.
//!
//! `mu = eta = 0.05 m` (so obstacles are inflated by 0.1 m), 201 x 41 nodes per channel.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns; a panic is a test failure

use std::sync::OnceLock;

use streamline_core::Timestamp;
use streamline_flow::sole::{Arena, Obstacle, Point, SoleError, SoleOptions, SolePlanner};
use streamline_flow::{
    AgentId, FlowConfig, Mode, OrcaOptions, OrcaPlanner, Phase, Plan, PlanError, PlanInput,
    Planner, Point3, SingularAgent, TeamAgent, TeamId, TeamInput, Warning,
};

const TICK_MS: u64 = 20;

/// The footprints as plain geometry, for an independent distance check.
#[derive(Clone, Copy)]
enum Shape {
    /// Centre, half-width, half-height.
    Rect(f64, f64, f64, f64),
    /// Centre, half-diagonals along x and y.
    Diamond(f64, f64, f64, f64),
}

const SHAPES: [Shape; 8] = [
    Shape::Rect(-1.6, -1.15, 0.25, 0.2),
    Shape::Diamond(0.0, -1.15, 0.3, 0.3),
    Shape::Rect(1.6, -1.15, 0.25, 0.2),
    Shape::Diamond(-0.8, -0.2, 0.3, 0.35),
    Shape::Rect(0.8, -0.2, 0.25, 0.25),
    Shape::Rect(-1.6, 1.1, 0.25, 0.2),
    Shape::Diamond(0.0, 1.1, 0.3, 0.3),
    Shape::Rect(1.6, 1.1, 0.25, 0.2),
];

fn obstacles() -> Vec<Obstacle> {
    SHAPES
        .iter()
        .map(|s| match *s {
            Shape::Rect(x, y, w, h) => Obstacle::Rectangle {
                centre: Point::new(x, y),
                half_width_m: w,
                half_height_m: h,
            },
            Shape::Diamond(x, y, w, h) => Obstacle::diamond(Point::new(x, y), w, h),
        })
        .collect()
}

fn arena() -> Arena {
    Arena::new(-2.5, 2.5, -2.5, 2.5)
}

/// Distance from `(px, py)` to a footprint (negative inside), written independently of the
/// crate: segment distances for the diamond, the box formula for the rectangle.
fn distance(s: Shape, px: f64, py: f64) -> f64 {
    match s {
        Shape::Rect(cx, cy, w, h) => {
            let (dx, dy) = ((px - cx).abs() - w, (py - cy).abs() - h);
            let outside = dx.max(0.0).hypot(dy.max(0.0));
            outside + dx.max(dy).min(0.0)
        }
        Shape::Diamond(cx, cy, w, h) => {
            let v = [(cx + w, cy), (cx, cy + h), (cx - w, cy), (cx, cy - h)];
            let mut d = f64::INFINITY;
            for k in 0..4 {
                let (a, b) = (v[k], v[(k + 1) % 4]);
                let (ex, ey) = (b.0 - a.0, b.1 - a.1);
                let t = (((px - a.0) * ex + (py - a.1) * ey) / (ex * ex + ey * ey)).clamp(0.0, 1.0);
                d = d.min((px - a.0 - t * ex).hypot(py - a.1 - t * ey));
            }
            let inside = ((px - cx) / w).abs() + ((py - cy) / h).abs() < 1.0;
            if inside { -d } else { d }
        }
    }
}

/// Smallest distance from a point to any obstacle footprint, metres.
fn clearance(p: Point3) -> f64 {
    SHAPES
        .iter()
        .map(|&s| distance(s, p.x, p.y))
        .fold(f64::INFINITY, f64::min)
}

/// The planner on the paper's arena, meshed once for all tests.
fn paper_planner(cfg: FlowConfig) -> SolePlanner {
    static BASE: OnceLock<SolePlanner> = OnceLock::new();
    let base = BASE.get_or_init(|| {
        SolePlanner::new(
            &arena(),
            &obstacles(),
            &SoleOptions::default(),
            FlowConfig::default(),
        )
        .unwrap()
    });
    if cfg == FlowConfig::default() {
        base.clone()
    } else {
        SolePlanner::new(&arena(), &obstacles(), &SoleOptions::default(), cfg).unwrap()
    }
}

fn agent(id: u32, x: f64, y: f64) -> TeamAgent {
    TeamAgent {
        id: AgentId(id),
        position: Point3::new(x, y, 1.0),
        goal: Point3::new(2.4, y, 1.0),
    }
}

/// Four agents at the left edge, one per channel, on lines away from the channels' middles.
fn starts() -> Vec<TeamAgent> {
    vec![
        agent(1, -2.4, -1.8),
        agent(2, -2.4, -0.7),
        agent(3, -2.4, 0.45),
        agent(4, -2.4, 1.8),
    ]
}

fn input<'a>(k: u64, teams: &'a [TeamInput<'a>], singular: &'a [SingularAgent]) -> PlanInput<'a> {
    PlanInput {
        now: Timestamp::from_millis(TICK_MS * k),
        teams,
        singular,
    }
}

/// Flies `planner` with perfect tracking until every agent has arrived (plus `extra` ticks),
/// at most `cap` ticks. Returns every plan.
fn fly(planner: &mut dyn Planner, agents: &[TeamAgent], extra: usize, cap: usize) -> Vec<Plan> {
    let mut team = agents.to_vec();
    let mut plans = Vec::new();
    let mut plan = Plan::new(planner.mode());
    let mut after = None;
    for k in 0..cap {
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &team,
        }];
        planner
            .tick(&input(k as u64, &teams, &[]), &mut plan)
            .unwrap();
        for (a, s) in team.iter_mut().zip(&plan.setpoints) {
            assert_eq!(a.id, s.id);
            a.position = s.position;
        }
        plans.push(plan.clone());
        if after.is_none() && plan.setpoints.iter().all(|s| s.phase == Phase::Arrived) {
            after = Some(k);
        }
        if after.is_some_and(|a| k >= a + extra) {
            break;
        }
    }
    plans
}

fn speed(v: Point3) -> f64 {
    v.x.hypot(v.y).hypot(v.z)
}

#[test]
fn paper_arena_run_is_safe_within_the_speed_limit_and_arrives() {
    let cfg = FlowConfig::default();
    let mut planner = paper_planner(cfg);
    let agents = starts();
    let dt = TICK_MS as f64 / 1000.0;
    let need = cfg.agent_radius_m + cfg.tracking_error_m;

    // Placement diagnostics on the first tick.
    let teams = [TeamInput {
        id: TeamId(1),
        agents: &agents,
    }];
    let mut plan = Plan::new(planner.mode());
    planner.tick(&input(0, &teams, &[]), &mut plan).unwrap();
    assert_eq!(plan.diagnostics.mode, Mode::Sole);
    assert!(plan.diagnostics.teams[0].replanned);
    let sole = plan.diagnostics.sole.clone().unwrap();
    assert_eq!(sole.channels.len(), 4);
    for c in &sole.channels {
        assert!(c.max_update_m <= sole.mesh_tolerance_m, "{c:?}");
        assert!(c.residual_m <= sole.mesh_tolerance_m, "{c:?}");
        assert!(
            c.min_jacobian > 0.0 && c.iterations > 0 && c.fine_sweeps > 0,
            "{c:?}"
        );
    }
    assert_eq!(sole.mesh_tolerance_m, 1e-9);
    assert!((sole.required_clearance_m - need).abs() < 1e-15);
    assert_eq!(sole.placements.len(), 4);
    for (k, p) in sole.placements.iter().enumerate() {
        assert_eq!(p.agent, agents[k].id);
        assert_eq!(p.channel, k, "one agent per channel");
        assert!(p.clearance.guaranteed_m >= need, "{p:?}");
        assert!(p.clearance.guaranteed_m >= sole.min_clearance_m);
    }
    assert!(sole.min_clearance_m >= need);
    assert!(sole.min_clearance_agent.is_some());

    let mut planner = paper_planner(cfg);
    let plans = fly(&mut planner, &agents, 10, 5000);
    let last = plans.last().unwrap();
    assert!(
        last.setpoints.iter().all(|s| s.phase == Phase::Arrived),
        "not all arrived after {} ticks",
        plans.len()
    );
    let mut limited = 0;
    let mut worst_gap = f64::INFINITY;
    let mut worst_ff_error: f64 = 0.0;
    for (k, p) in plans.iter().enumerate() {
        assert_eq!(p.setpoints.len(), 4);
        assert_eq!(p.diagnostics.mode, Mode::Sole);
        let rate = p.diagnostics.teams[0].phi_rate;
        assert!((0.0..=cfg.speed_mps).contains(&rate), "tick {k}: {rate}");
        if p.diagnostics
            .warnings
            .iter()
            .any(|w| matches!(w, Warning::SpeedLimited { .. }))
        {
            limited += 1;
        }
        for (i, s) in p.setpoints.iter().enumerate() {
            // Physical clearance >= mu + eta: the planned point is outside every inflated
            // obstacle.
            let c = clearance(s.position);
            worst_gap = worst_gap.min(c - need);
            assert!(c >= need - 1e-9, "tick {k} {:?}: clearance {c}", s.id);
            assert!(speed(s.velocity) <= cfg.speed_limit_mps * (1.0 + 1e-9));
            assert_eq!(s.position.z, 1.0);
            if k > 0 {
                let prev = plans[k - 1].setpoints[i];
                let step = (s.position.x - prev.position.x).hypot(s.position.y - prev.position.y);
                assert!(
                    step / dt <= cfg.speed_limit_mps * (1.0 + 1e-9),
                    "tick {k} {:?}: {} m/s",
                    s.id,
                    step / dt
                );
                // The feed-forward is the map's derivative: it agrees with the step.
                if s.phase == Phase::Flow && prev.phase == Phase::Flow && k > 1 {
                    let fd = Point3::new(
                        (s.position.x - prev.position.x) / dt,
                        (s.position.y - prev.position.y) / dt,
                        0.0,
                    );
                    let e = (s.velocity.x - fd.x).hypot(s.velocity.y - fd.y);
                    worst_ff_error = worst_ff_error.max(e);
                }
                if prev.phase == Phase::Arrived {
                    assert_eq!(s.phase, Phase::Arrived);
                    assert_eq!(s.position, prev.position, "arrived agents hold");
                }
            }
            if s.phase == Phase::Arrived {
                assert_eq!(s.velocity, Point3::new(0.0, 0.0, 0.0));
                assert!((s.position.x - 2.5).abs() < 1e-9, "{s:?}");
            }
        }
    }
    // These lines are stretched by less than 0.98 v_max / v = 1.63 (the binding case is tested
    // below), so the team flew at v throughout; the feed-forward is close to the secant velocity (the derivative at the step's
    // end).
    assert_eq!(limited, 0);
    // Measured: about 2 mm/s.
    assert!(worst_ff_error < 0.01, "{worst_ff_error}");
    assert!(worst_gap >= -1e-9 && worst_gap.is_finite());
    // Each agent ends in its own channel.
    for (s, a) in last.setpoints.iter().zip(&agents) {
        let rows = [-2.5, -1.15, -0.2, 1.1, 2.5];
        let ch = |y: f64| rows.windows(2).position(|w| y >= w[0] && y < w[1]);
        assert_eq!(ch(s.position.y), ch(a.position.y), "{s:?}");
    }
}

#[test]
fn formation_is_rigid_in_the_planning_plane() {
    let mut planner = paper_planner(FlowConfig::default());
    let agents = starts();
    let mut team = agents.clone();
    let mut plan = Plan::new(planner.mode());
    let mut prev: Option<Vec<(f64, f64)>> = None;
    let dt = TICK_MS as f64 / 1000.0;
    for k in 0..400 {
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &team,
        }];
        planner.tick(&input(k, &teams, &[]), &mut plan).unwrap();
        let now: Vec<(f64, f64)> = agents
            .iter()
            .map(|a| {
                let q = planner.planning(a.id).unwrap();
                (q.phi_m, q.psi_m)
            })
            .collect();
        if let Some(prev) = &prev {
            let rate = plan.diagnostics.teams[0].phi_rate;
            for (p, n) in prev.iter().zip(&now) {
                assert_eq!(p.1, n.1, "psi is kept");
                assert!(
                    (n.0 - p.0 - rate * dt).abs() < 1e-12,
                    "tick {k}: one common rate"
                );
            }
        }
        prev = Some(now);
        for (a, s) in team.iter_mut().zip(&plan.setpoints) {
            a.position = s.position;
        }
    }
}

#[test]
fn a_binding_speed_limit_scales_the_common_rate() {
    // The limit equals the nominal speed: wherever a line is stretched, the rate must drop.
    let cfg = FlowConfig {
        speed_mps: 0.4,
        speed_limit_mps: 0.4,
        ..FlowConfig::default()
    };
    let mut planner = paper_planner(cfg);
    // Lines close to the rectangles' faces (the map's stretch is largest there).
    let agents = [agent(1, -2.4, -1.177), agent(2, -2.4, -0.219)];
    let plans = fly(&mut planner, &agents, 0, 6000);
    assert!(
        plans
            .last()
            .unwrap()
            .setpoints
            .iter()
            .all(|s| s.phase == Phase::Arrived)
    );
    let dt = TICK_MS as f64 / 1000.0;
    let mut slowest = f64::INFINITY;
    for (k, p) in plans.iter().enumerate().skip(1) {
        let rate = p.diagnostics.teams[0].phi_rate;
        for (i, s) in p.setpoints.iter().enumerate() {
            let prev = plans[k - 1].setpoints[i];
            let step = (s.position.x - prev.position.x).hypot(s.position.y - prev.position.y);
            assert!(step / dt <= cfg.speed_limit_mps * (1.0 + 1e-9), "tick {k}");
            assert!(speed(s.velocity) <= cfg.speed_limit_mps * (1.0 + 1e-9));
        }
        if p.setpoints.iter().any(|s| s.phase == Phase::Flow) {
            slowest = slowest.min(rate);
            let limited =
                p.diagnostics.warnings.iter().any(
                    |w| matches!(w, Warning::SpeedLimited { phi_rate, .. } if *phi_rate == rate),
                );
            assert_eq!(limited, rate < cfg.speed_mps, "tick {k}: rate {rate}");
        }
    }
    // Somewhere a line is stretched well beyond 1, so the rate fell well below v.
    // Measured: about 0.051 m/s, a stretch of about 7.6 (the lines hug rectangle faces).
    assert!(slowest < 0.25 * cfg.speed_mps, "{slowest}");
}

#[test]
fn runs_are_bit_identical() {
    let agents = starts();
    let a = fly(&mut paper_planner(FlowConfig::default()), &agents, 2, 5000);
    let b = fly(&mut paper_planner(FlowConfig::default()), &agents, 2, 5000);
    assert_eq!(a.len(), b.len());
    let bits = |p: &Point3| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
    for (pa, pb) in a.iter().zip(&b) {
        assert_eq!(pa, pb);
        for (sa, sb) in pa.setpoints.iter().zip(&pb.setpoints) {
            assert_eq!(bits(&sa.position), bits(&sb.position));
            assert_eq!(bits(&sa.velocity), bits(&sb.velocity));
        }
        assert_eq!(
            pa.diagnostics.teams[0].phi_rate.to_bits(),
            pb.diagnostics.teams[0].phi_rate.to_bits()
        );
    }
}

#[test]
fn the_same_input_runs_through_orca() {
    // The station can fly any scenario with either planner: the SOLE inputs (one team, goals
    // downstream in each agent's channel) are valid ORCA inputs. ORCA knows nothing of the
    // obstacles; only the interface is compared here.
    let agents = starts();
    let mut planners: [Box<dyn Planner>; 2] = [
        Box::new(paper_planner(FlowConfig::default())),
        Box::new(OrcaPlanner::new(
            FlowConfig::default(),
            OrcaOptions::default(),
        )),
    ];
    for planner in &mut planners {
        let mode = planner.mode();
        let plans = fly(planner.as_mut(), &agents, 0, 300);
        assert_eq!(plans.len(), 300);
        let last = plans.last().unwrap();
        assert_eq!(last.diagnostics.mode, mode);
        assert_eq!(last.setpoints.len(), agents.len());
        for (s, a) in last.setpoints.iter().zip(&agents) {
            assert_eq!(s.id, a.id);
            assert!(s.position.x > a.position.x + 1.0, "{mode:?}: {s:?}");
            assert!(speed(s.velocity) <= 0.5 * (1.0 + 1e-6));
        }
    }
}

/// Ticks a single team once at `k`.
fn tick_once(planner: &mut SolePlanner, k: u64, agents: &[TeamAgent]) -> Result<Plan, PlanError> {
    let teams = [TeamInput {
        id: TeamId(1),
        agents,
    }];
    let mut plan = Plan::new(planner.mode());
    planner
        .tick(&input(k, &teams, &[]), &mut plan)
        .map(|()| plan)
}

/// What a placement error must look like.
type Check = fn(&SoleError) -> bool;

#[test]
fn placement_errors_name_the_agent() {
    let good = agent(1, -2.4, -1.8);
    let cases: [(TeamAgent, Check); 4] = [
        // Inside the rectangle at (-1.6, -1.15), obstacle 0.
        (agent(7, -1.6, -1.1), |e| {
            matches!(
                e,
                SoleError::AgentInObstacle {
                    agent: 1,
                    obstacle: 0
                }
            )
        }),
        // 5 cm above the same rectangle: inside its safety margin, so in no channel.
        (agent(7, -1.6, -0.9), |e| {
            matches!(e, SoleError::AgentOutsideChannels { agent: 1, .. })
        }),
        // Outside the arena.
        (
            agent(7, 3.0, 0.0),
            |e| matches!(e, SoleError::AgentOutsideChannels { agent: 1, x_m, .. } if *x_m == 3.0),
        ),
        // On a row's ordinate: its line is a channel boundary, which touches the inflated
        // obstacles.
        (agent(7, -2.4, -0.2), |e| {
            matches!(e, SoleError::InsufficientClearance { agent: 1, .. })
        }),
    ];
    for (bad, check) in cases {
        let mut planner = paper_planner(FlowConfig::default());
        // First alone, then joining a running team: the planner is unchanged by the failure.
        tick_once(&mut planner, 0, &[good]).unwrap();
        tick_once(&mut planner, 1, &[good]).unwrap();
        let before = planner.clone();
        match tick_once(&mut planner, 2, &[good, bad]) {
            Err(PlanError::Sole { agent, error }) => {
                assert_eq!(agent, AgentId(7));
                assert!(check(&error), "{error:?}");
                assert!(
                    PlanError::Sole { agent, error }
                        .to_string()
                        .starts_with("agent 7 cannot be placed")
                );
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(planner, before);
        // The team carries on.
        let p = tick_once(&mut planner, 2, &[good]).unwrap();
        assert!(p.diagnostics.teams[0].phi_rate > 0.0);
    }
}

#[test]
fn other_input_errors() {
    let mut planner = paper_planner(FlowConfig::default());
    let a = [agent(1, -2.4, -1.8)];
    let b = [agent(2, -2.4, 1.8)];
    let two = [
        TeamInput {
            id: TeamId(1),
            agents: &a,
        },
        TeamInput {
            id: TeamId(2),
            agents: &b,
        },
    ];
    let mut plan = Plan::new(Mode::Sole);
    assert!(matches!(
        planner.tick(&input(0, &two, &[]), &mut plan),
        Err(PlanError::TeamCount {
            mode: Mode::Sole,
            got: 2,
            ..
        })
    ));
    tick_once(&mut planner, 5, &a).unwrap();
    assert!(matches!(
        tick_once(&mut planner, 4, &a),
        Err(PlanError::TimeWentBackwards { .. })
    ));
    let dup = [agent(1, -2.4, -1.8), agent(1, -2.4, 1.8)];
    assert_eq!(
        tick_once(&mut planner, 6, &dup).unwrap_err(),
        PlanError::DuplicateAgent(AgentId(1))
    );
}

#[test]
fn construction_errors() {
    // A tall block in the middle row closes the channel below it.
    let blocked = [
        Obstacle::Rectangle {
            centre: Point::new(-1.0, -1.0),
            half_width_m: 0.2,
            half_height_m: 0.2,
        },
        Obstacle::Rectangle {
            centre: Point::new(1.0, 0.0),
            half_width_m: 0.2,
            half_height_m: 0.95,
        },
        Obstacle::Rectangle {
            centre: Point::new(-1.0, 0.0),
            half_width_m: 0.2,
            half_height_m: 0.2,
        },
    ];
    let r = SolePlanner::new(
        &arena(),
        &blocked,
        &SoleOptions::default(),
        FlowConfig::default(),
    );
    assert!(
        matches!(r, Err(SoleError::PinchedChannel { channel: 1, .. })),
        "{r:?}"
    );
    let r = SolePlanner::new(
        &Arena::new(1.0, -1.0, -1.0, 1.0),
        &[],
        &SoleOptions::default(),
        FlowConfig::default(),
    );
    assert_eq!(r.unwrap_err(), SoleError::InvalidArena);
}

#[test]
fn singular_agents_hold_the_team_until_gone() {
    let mut planner = paper_planner(FlowConfig::default());
    let agents = starts();
    for k in 0..5 {
        tick_once(&mut planner, k, &agents).unwrap();
    }
    let before: Vec<_> = agents.iter().map(|a| planner.planning(a.id)).collect();
    let failed = [SingularAgent {
        id: AgentId(9),
        position: Point3::new(0.0, 0.4, 1.0),
        radius: 0.3,
        velocity: Point3::new(0.0, 0.0, 0.0),
    }];
    let teams = [TeamInput {
        id: TeamId(1),
        agents: &agents,
    }];
    let mut plan = Plan::new(Mode::Sole);
    for k in 5..10 {
        planner.tick(&input(k, &teams, &failed), &mut plan).unwrap();
        assert_eq!(plan.diagnostics.teams[0].phi_rate, 0.0);
        assert!(
            plan.diagnostics
                .warnings
                .contains(&Warning::SingularNotWrapped { agent: AgentId(9) })
        );
        assert!(
            plan.setpoints
                .iter()
                .all(|s| s.velocity == Point3::new(0.0, 0.0, 0.0))
        );
    }
    let held: Vec<_> = agents.iter().map(|a| planner.planning(a.id)).collect();
    assert_eq!(before, held);
    let p = tick_once(&mut planner, 10, &agents).unwrap();
    assert!(p.diagnostics.teams[0].phi_rate > 0.0);
    assert!(
        p.diagnostics.warnings.is_empty(),
        "{:?}",
        p.diagnostics.warnings
    );
}

#[test]
fn agents_join_and_leave() {
    let mut planner = paper_planner(FlowConfig::default());
    let mut team = vec![agent(1, -2.4, -1.8), agent(2, -2.4, -0.7)];
    for k in 0..20 {
        let p = tick_once(&mut planner, k, &team).unwrap();
        for (a, s) in team.iter_mut().zip(&p.setpoints) {
            a.position = s.position;
        }
    }
    let phi1 = planner.planning(AgentId(1)).unwrap().phi_m;
    // A third agent joins at the left edge of channel 2, and agent 2 leaves.
    team.push(agent(3, -2.4, 0.45));
    team.remove(1);
    let p = tick_once(&mut planner, 20, &team).unwrap();
    assert!(p.diagnostics.teams[0].replanned);
    let sole = p.diagnostics.sole.unwrap();
    let ids: Vec<AgentId> = sole.placements.iter().map(|c| c.agent).collect();
    assert_eq!(ids, [AgentId(1), AgentId(3)]);
    assert_eq!(sole.placements[1].channel, 2);
    assert!(planner.planning(AgentId(2)).is_none());
    // The newcomer is placed and the team keeps moving at the common rate.
    let q1 = planner.planning(AgentId(1)).unwrap().phi_m;
    assert!(q1 > phi1);
    assert_eq!(p.setpoints.len(), 2);
}

#[test]
fn rotated_frame_flies_along_theta() {
    // theta = 90 degrees: the team flies along world +y. One diamond at the world origin; the
    // arena is given in the channel frame.
    let options = SoleOptions {
        theta_rad: std::f64::consts::FRAC_PI_2,
        mesh: streamline_flow::sole::MeshOptions {
            nodes_phi: 101,
            nodes_psi: 21,
            ..Default::default()
        },
        ..SoleOptions::default()
    };
    let mut planner = SolePlanner::new(
        &Arena::new(-2.0, 2.0, -2.0, 2.0),
        &[Obstacle::diamond(Point::new(0.0, 0.0), 0.3, 0.3)],
        &options,
        FlowConfig::default(),
    )
    .unwrap();
    // World (0.05, -1.9): channel frame X = y = -1.9, Y = -x = -0.05, just below the row.
    let agents = [TeamAgent {
        id: AgentId(1),
        position: Point3::new(0.05, -1.9, 1.0),
        goal: Point3::new(0.05, 1.9, 1.0),
    }];
    let plans = fly(&mut planner, &agents, 0, 3000);
    let last = plans.last().unwrap().setpoints[0];
    assert_eq!(last.phase, Phase::Arrived);
    assert!((last.position.y - 2.0).abs() < 1e-9, "{last:?}");
    for p in &plans {
        let s = p.setpoints[0];
        let d = distance(
            Shape::Diamond(0.0, 0.0, 0.3, 0.3),
            s.position.x,
            s.position.y,
        );
        assert!(d >= 0.1 - 1e-9, "{s:?}");
    }
}

#[test]
fn tracking_errors_are_reported_but_the_plan_carries_on() {
    let mut planner = paper_planner(FlowConfig::default());
    let mut team = vec![agent(1, -2.4, -1.8)];
    tick_once(&mut planner, 0, &team).unwrap();
    let psi = planner.planning(AgentId(1)).unwrap().psi_m;
    let p1 = tick_once(&mut planner, 1, &team).unwrap();
    assert!(p1.diagnostics.warnings.is_empty());
    // The agent is measured 8 cm off its plan (more than eta = 5 cm).
    let planned = p1.setpoints[0].position;
    team[0].position = Point3::new(planned.x, planned.y + 0.08, 1.0);
    let p2 = tick_once(&mut planner, 2, &team).unwrap();
    let errs: Vec<_> = p2
        .diagnostics
        .warnings
        .iter()
        .filter_map(|w| match w {
            Warning::TrackingError { agent, error } => Some((*agent, *error)),
            _ => None,
        })
        .collect();
    assert_eq!(errs.len(), 1);
    assert_eq!(errs[0].0, AgentId(1));
    assert!((errs[0].1 - 0.08).abs() < 1e-12, "{errs:?}");
    // The planned line is kept: the plan does not jump to the measurement.
    assert_eq!(planner.planning(AgentId(1)).unwrap().psi_m, psi);
    assert!((p2.setpoints[0].position.y - team[0].position.y).abs() > 0.07);
}
