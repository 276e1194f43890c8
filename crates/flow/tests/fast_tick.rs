//! The fast (far-field) evaluation inside a whole SNCF run: it is really used, the planned
//! formation matches the exact-evaluation run to within the Newton tolerance's effect, and
//! every planned step keeps its exact clearance to every disc.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns; a panic is a test failure

use streamline_core::Timestamp;
use streamline_flow::field::segment_point_distance;
use streamline_flow::{
    AgentId, FarFieldOptions, FlowConfig, Plan, PlanInput, Planner, Point3, SingularAgent,
    SncfPlanner, TeamAgent, TeamId, TeamInput, Warning,
};

const DELTA: f64 = 0.4;

/// A 5 x 5 grid of failures 2 m apart and a 7 x 7 formation (0.45 m pitch) upstream of it,
/// lattice points near a failure left out.
fn scenario() -> (Vec<TeamAgent>, Vec<SingularAgent>) {
    let singular: Vec<SingularAgent> = (0..25)
        .map(|k| SingularAgent {
            id: AgentId(1000 + k),
            position: Point3::new(2.0 * (k % 5) as f64, 2.0 * (k / 5) as f64 + 0.3, 1.0),
            radius: DELTA,
            velocity: Point3::new(0.0, 0.0, 0.0),
        })
        .collect();
    let mut agents = Vec::new();
    for r in 0..7 {
        for c in 0..7 {
            let p = Point3::new(-3.5 + 0.45 * c as f64, 2.5 + 0.45 * r as f64, 1.0);
            if singular
                .iter()
                .all(|s| (p.xy() - s.position.xy()).norm() > 0.6)
            {
                agents.push(TeamAgent {
                    id: AgentId(agents.len() as u32),
                    position: p,
                    goal: Point3::new(p.x + 50.0, p.y, 1.0),
                });
            }
        }
    }
    (agents, singular)
}

/// Fly `ticks` ticks of 10 ms with perfect tracking; the plans and the planner.
fn run(cfg: FlowConfig, ticks: u64) -> (Vec<Plan>, SncfPlanner) {
    let (mut agents, singular) = scenario();
    let mut planner = SncfPlanner::new(cfg, 0.0);
    let mut plan = Plan::new(planner.mode());
    let mut plans = Vec::new();
    for k in 0..ticks {
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &agents,
        }];
        let input = PlanInput {
            now: Timestamp::from_millis(10 * k),
            teams: &teams,
            singular: &singular,
        };
        planner.tick(&input, &mut plan).unwrap();
        for a in agents.iter_mut() {
            a.position = plan.setpoint(a.id).unwrap().position;
        }
        plans.push(plan.clone());
    }
    (plans, planner)
}

#[test]
fn fast_run_matches_exact_run_and_every_step_keeps_clear() {
    let ticks = 600;
    let (fast, planner) = run(FlowConfig::default(), ticks);
    let exact_cfg = FlowConfig {
        far_field: FarFieldOptions {
            enabled: false,
            ..FarFieldOptions::default()
        },
        ..FlowConfig::default()
    };
    let (exact, exact_planner) = run(exact_cfg, ticks);
    let cells = planner.fast_field().map_or(0, |f| f.cell_count());
    assert!(cells > 10, "the fast evaluation was used: {cells} cells");
    assert!(exact_planner.fast_field().is_none());
    let (_, singular) = scenario();
    let check = FlowConfig::default().field.check_tolerance_m;
    let mut worst_gap = 0.0f64;
    let mut closest = f64::INFINITY;
    for (k, (pf, pe)) in fast.iter().zip(&exact).enumerate() {
        for w in &pf.diagnostics.warnings {
            assert!(
                !matches!(
                    w,
                    Warning::NewtonFailed { .. } | Warning::StepRejected { .. }
                ),
                "tick {k}: {w:?}"
            );
        }
        for (a, b) in pf.setpoints.iter().zip(&pe.setpoints) {
            assert_eq!(a.id, b.id);
            worst_gap = worst_gap.max((a.position.xy() - b.position.xy()).norm());
        }
        // The step from the previous tick, against every disc, exactly.
        if k > 0 {
            for (a, prev) in pf.setpoints.iter().zip(&fast[k - 1].setpoints) {
                for s in &singular {
                    let d = segment_point_distance(
                        prev.position.xy(),
                        a.position.xy(),
                        s.position.xy(),
                    );
                    closest = closest.min(d);
                    assert!(d >= DELTA - check, "tick {k} {}: {d}", a.id);
                }
            }
        }
    }
    // Both solve to 1e-7 m in (phi, psi); |f'| >= 0.1 or so on the flown region.
    assert!(
        worst_gap < 1e-5,
        "fast and exact plans differ by {worst_gap} m"
    );
    assert!(
        closest < DELTA + 0.3,
        "the formation did pass near the discs: {closest}"
    );
    let moved = fast.last().unwrap().setpoints[0].position.x - scenario().0[0].position.x;
    assert!(moved > 1.0, "the formation flew: {moved} m");
    // Deterministic: a second fast run gives the same bits.
    let (again, _) = run(FlowConfig::default(), ticks);
    for (a, b) in fast.iter().zip(&again) {
        for (x, y) in a.setpoints.iter().zip(&b.setpoints) {
            assert_eq!(x.position.x.to_bits(), y.position.x.to_bits());
            assert_eq!(x.position.y.to_bits(), y.position.y.to_bits());
            assert_eq!(x.velocity.x.to_bits(), y.velocity.x.to_bits());
            assert_eq!(x.velocity.y.to_bits(), y.velocity.y.to_bits());
        }
    }
}
